"""argparse value types shared by the subcommands: a bad value is a one-line usage error (exit 2),
never a traceback later or a value that silently does something else (``--port -5`` binding 65531,
``--limit -2`` dropping the last two demos, ``--max-batch 0`` spinning a core)."""
from __future__ import annotations

import argparse
import math
from typing import Callable


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"want a finite number, got {text!r}")
    return x


def _checked(parse: Callable[[str], float], ok: Callable[[float], bool], want: str) -> Callable[[str], float]:
    def check(text: str):
        x = parse(text)
        if not ok(x):
            raise argparse.ArgumentTypeError(f"{want}, got {text}")
        return x
    return check


positive_int = _checked(_int, lambda n: n >= 1, "must be >= 1")
nonneg_int = _checked(_int, lambda n: n >= 0, "must be >= 0")
seed = _checked(_int, lambda n: 0 <= n < 2**63, "a seed is 0..2^63-1")  # (torch's and numpy's generators take these)
port = _checked(_int, lambda n: 0 <= n <= 65535, "a port is 0..65535 (0 picks a free one)")
nonneg_float = _checked(_float, lambda x: x >= 0, "must be >= 0")
positive_float = _checked(_float, lambda x: x > 0, "must be > 0")


def host(text: str) -> str:
    """``--host``: a name or address to bind; a bare IPv6 address (``::``) is bracketed for grpc."""
    text = text.strip()
    if not text:
        raise argparse.ArgumentTypeError("want a host name or address (127.0.0.1, 0.0.0.0, ::)")
    return f"[{text}]" if ":" in text and not text.startswith("[") else text


GRPC_SCHEMES = ("dns:", "unix:", "unix-abstract:", "ipv4:", "ipv6:", "vsock:")


def server_address(text: str) -> str:
    """``--server``: HOST:PORT (or a grpc target with its scheme, e.g. ``unix:/run/qoq.sock``). A URL, a missing
    port (grpc took 443) or a port out of range was waited on for 10 s, then "no QoQ server answering"."""
    text = text.strip()
    if text.lower().startswith(("http://", "https://", "grpc://", "grpcs://")):
        rest = text.split("://", 1)[1].rstrip("/")
        rest = rest if ":" in rest.rsplit("]", 1)[-1] else f"{rest}:PORT"
        raise argparse.ArgumentTypeError(f"want HOST:PORT, got the URL {text!r}: give it without its scheme "
                                         f"({rest}; TLS is --tls-root)")
    if text.lower().startswith(GRPC_SCHEMES):
        return text
    name, sep, num = text.rpartition(":")
    if not sep or not name or "]" in num or (":" in name and not name.startswith("[")):
        raise argparse.ArgumentTypeError(f"want HOST:PORT (e.g. localhost:50051, [::1]:50051: the port of qoq serve's "
                                         f"'listening on' line), got {text!r}")
    if not (num.isascii() and num.isdigit() and 1 <= int(num) <= 65535):
        raise argparse.ArgumentTypeError(f"want HOST:PORT with a port in 1..65535, got {text!r}")
    return text


def obs_keys(text: str) -> list[str] | None:
    """``--obs-keys a,b``: the keys in order; a key named twice is refused (its columns would be read twice)."""
    keys = [k.strip() for k in text.split(",") if k.strip()]  # ("state, agent_pos": no key ' agent_pos')
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"names {', '.join(twice)} twice; name each observation key once")
    return keys or None


def proj_dim(text: str) -> int | None:
    """OPORP's k: an integer >= 1, or ``none`` / ``exact`` for exact (unprojected) gradients."""
    if text.lower() in ("none", "exact"):
        return None
    k = _int(text)
    if k < 1:
        raise argparse.ArgumentTypeError(f"k must be >= 1 (or 'none' for exact gradients), got {k}")
    return k


SMALL_K = 256


def small_k_note(k: int | None, flag: str = "--proj-dim") -> str | None:
    """A note for a k so small that OPORP's noise may swamp the scores (``--proj-dim 1`` was taken silently):
    the estimate of a cosine near 0 has a standard deviation of about 1/sqrt(k)."""
    if k is None or k >= SMALL_K:
        return None
    return (f"note: {flag} {k} is small: OPORP estimates a cosine near 0 with a standard deviation of about "
            f"1/sqrt(k) = {k ** -0.5:.2f}, which may swamp the differences between pair scores "
            f"(k >= {SMALL_K} keeps it under {SMALL_K ** -0.5:.2f}; 'none' scores with the exact gradients)")


K_UNSET = object()  # --proj-dim left out: a k the user did not choose is not refused for being over the gradient size


def resolve_k(given: object, default: int, d: int) -> int | None:
    """The k of a ``--proj-dim`` (``K_UNSET`` when left out) for a gradient of ``d`` coordinates: left out,
    ``default``, or the exact gradients (None, with a note) when ``d <= default`` (OPORP would not compress);
    given, refused over ``d`` before any work (bins past d stay empty; 1e9 ended in a 447 GiB allocation)."""
    import sys

    from qoq.indexer.featurize import check_proj_dim

    if given is K_UNSET:
        if d <= default:
            print(f"note: the chosen layers have {d} gradient parameters, not more than the default k = {default}: "
                  f"scoring with the exact gradients (dim {d}; --proj-dim K to project anyway)", file=sys.stderr)
            return None
        return default
    check_proj_dim(given, d)  # type: ignore[arg-type]
    return given  # type: ignore[return-value]
