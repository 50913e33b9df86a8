"""``qoq.client``: talk to a QoQ scoring server from a teleop station (grpcio, protobuf, numpy; no torch)."""
from .api import QoQClient, StreamClosed, StreamEnded, TrajectoryStream, connect
from .errors import failed_pair
from .resilient import Backoff, ResilientStation, retry_call

__all__ = ["Backoff", "QoQClient", "ResilientStation", "StreamClosed", "StreamEnded", "TrajectoryStream", "connect",
           "failed_pair", "retry_call"]
