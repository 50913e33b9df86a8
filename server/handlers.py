"""Registers the Scoring service like the generated ``add_ScoringServicer_to_server``, except that a
request that does not parse becomes an :class:`Undecodable` marker instead of grpc's own error (the
thread-pool server answered INTERNAL, the aio server UNKNOWN -- which clients retry). The servicer's
first check of every request and stream item (``check_unknown``) turns the marker into
INVALID_ARGUMENT, so both servers answer alike."""
from __future__ import annotations

from typing import Callable

import grpc
from google.protobuf.message import DecodeError, Message

from qoq.proto.qoq.v1 import qoq_pb2 as pb

_KIND = {(False, False): grpc.unary_unary_rpc_method_handler, (False, True): grpc.unary_stream_rpc_method_handler,
         (True, False): grpc.stream_unary_rpc_method_handler, (True, True): grpc.stream_stream_rpc_method_handler}


class Undecodable:
    """A request whose bytes are not a valid ``type_name`` message."""

    __slots__ = ("reason",)

    def __init__(self, reason: str) -> None:
        self.reason = reason


def _lenient(cls: type[Message]) -> Callable[[bytes], Message | Undecodable]:
    def parse(data: bytes) -> Message | Undecodable:
        try:
            return cls.FromString(data)
        except DecodeError as e:
            return Undecodable(f"the {cls.DESCRIPTOR.full_name} request does not parse ({e})")
    return parse


def add_scoring_service(servicer, server) -> None:
    service = pb.DESCRIPTOR.services_by_name["Scoring"]
    handlers = {}
    for m in service.methods:
        request, response = getattr(pb, m.input_type.name), getattr(pb, m.output_type.name)
        handlers[m.name] = _KIND[m.client_streaming, m.server_streaming](
            getattr(servicer, m.name), request_deserializer=_lenient(request),
            response_serializer=response.SerializeToString)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    if hasattr(server, "add_registered_method_handlers"):  # (grpcio >= 1.62: faster method lookup)
        server.add_registered_method_handlers(service.full_name, handlers)
