"""``qoq.client``: talk to a QoQ scoring server from a teleop station (grpcio, protobuf, numpy; no torch)."""
from .api import QoQClient, TrajectoryStream, connect

__all__ = ["QoQClient", "TrajectoryStream", "connect"]
