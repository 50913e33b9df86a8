"""What a trajectory or validation id may be, as the proto says (``Pair.trajectory_id``): 1 to 256
characters, none of them a control character (C0, DEL, C1) or a line / paragraph separator, not all white
space. The server refuses other ids; ``qoq stream`` checks an
archive's ids with the same rule before it streams any demo (it had streamed the others, then exit 2,
leaving the server's ranking without those demos).

Ids are echoed in error details, which travel in gRPC trailers (a 16 KiB limit on the whole metadata):
an error naming a 20,000-character id reached the client as RESOURCE_EXHAUSTED ("metadata size exceeds
hard limit"), which a station retries, instead of its own status. Control characters (NUL, newlines)
make ids that print as others in ``qoq top`` and logs."""
from __future__ import annotations

import re

MAX_ID_CHARS = 256
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")  # Unicode's Cc (C0, DEL, C1) and the line/paragraph separators


def id_problem(value: str, what: str = "trajectory_id") -> str | None:
    """Why ``value`` may not be an id (a sentence naming ``what``), or None when it may."""
    if not value:
        return f"{what} must be non-empty"
    if len(value) > MAX_ID_CHARS:
        return f"{what} has {len(value)} characters, at most {MAX_ID_CHARS} are allowed (it begins {value[:40]!r})"
    bad = _CONTROL.search(value)
    if bad:
        kind = "a line or paragraph separator" if bad.group() in "\u2028\u2029" else "a control character"
        return f"{what} {value!r} holds {kind} ({bad.group()!r} at {bad.start()})"
    if not value.strip():
        return f"{what} {value!r} is blank (white space only)"
    return None


STATION_METADATA = "qoq-station"  # a call's metadata: the name a station gives itself (TrajectoryScore.station)
MAX_STATION_CHARS = 64


def station_name_problem(value: str) -> str | None:
    """Why ``value`` may not be a station's name for itself (``qoq-station`` metadata: 1 to 64 printable ASCII
    characters, no '/', which joins it to the name the server knows the caller by), or None when it may."""
    if not value or len(value) > MAX_STATION_CHARS:
        return f"a station name has 1 to {MAX_STATION_CHARS} characters, not {len(value)}"
    if not (value.isascii() and value.isprintable()) or "/" in value or value != value.strip():
        return f"station name {value!r}: printable ASCII without '/' or surrounding spaces"
    return None
