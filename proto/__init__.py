"""``qoq.proto``: the ``qoq.v1`` wire contract (qoq/v1/qoq.proto and its committed stubs)."""

# ScoreStream's initial metadata, sent as soon as the server accepts a stream (see the proto's comment)
ACCEPTED = ("qoq-accepted", "1")
