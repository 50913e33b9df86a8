"""The id rule of the proto (qoq.proto.ids), as the server's InvalidInput."""
from __future__ import annotations

from qoq.indexer.errors import InvalidInput
from qoq.proto.ids import MAX_ID_CHARS, id_problem

__all__ = ["MAX_ID_CHARS", "check_id"]


def check_id(value: str, what: str = "trajectory_id") -> None:
    problem = id_problem(value, what)
    if problem:
        raise InvalidInput(problem)
