"""``qoq.proto``: the ``qoq.v1`` wire contract (qoq/v1/qoq.proto and its committed stubs)."""

# ScoreStream's initial metadata, sent as soon as the server accepts a stream (see the proto's comment)
ACCEPTED = ("qoq-accepted", "1")

# an error about one pair names it in its trailing metadata (see the proto's "Failed pairs")
FAILED_TRAJECTORY = "qoq-trajectory-id-bin"  # the id, UTF-8 bytes
FAILED_STEP = "qoq-step"  # decimal
