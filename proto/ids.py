"""What a trajectory or validation id may be, as the proto says (``Pair.trajectory_id``): 1 to 256
characters, none of them a control character. The server refuses other ids; ``qoq stream`` checks an
archive's ids with the same rule before it streams any demo (it had streamed the others, then exit 2,
leaving the server's ranking without those demos).

Ids are echoed in error details, which travel in gRPC trailers (a 16 KiB limit on the whole metadata):
an error naming a 20,000-character id reached the client as RESOURCE_EXHAUSTED ("metadata size exceeds
hard limit"), which a station retries, instead of its own status. Control characters (NUL, newlines)
make ids that print as others in ``qoq top`` and logs."""
from __future__ import annotations

import re

MAX_ID_CHARS = 256
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def id_problem(value: str, what: str = "trajectory_id") -> str | None:
    """Why ``value`` may not be an id (a sentence naming ``what``), or None when it may."""
    if not value:
        return f"{what} must be non-empty"
    if len(value) > MAX_ID_CHARS:
        return f"{what} has {len(value)} characters, at most {MAX_ID_CHARS} are allowed (it begins {value[:40]!r})"
    bad = _CONTROL.search(value)
    if bad:
        return f"{what} {value!r} holds a control character ({bad.group()!r} at {bad.start()})"
    return None
