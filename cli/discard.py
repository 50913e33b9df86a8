"""``qoq discard``: an operator throws takes away on a running server (``DiscardTrajectory``): out of its ranking,
budget and counts for good, durably. Imports no torch."""
from __future__ import annotations

import argparse
import sys

from . import connection
from .argtypes import positive_float
from .top import idle_text

# a refusal no other id gets past: the rest are not tried
_FATAL = ("UNAUTHENTICATED", "PERMISSION_DENIED", "UNAVAILABLE", "DEADLINE_EXCEEDED")


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("discard", help="throw takes away on a server: out of its ranking and budget for good")
    connection.client_args(d)
    d.add_argument("ids", nargs="*", metavar="ID", help="trajectory ids to discard")
    d.add_argument("--from", dest="from_file", metavar="FILE",
                   help="also the ids in FILE, one a line (blank lines and # comments skipped; - reads stdin)")
    d.add_argument("--idle-over", type=positive_float, metavar="SECONDS",
                   help="also every open take idle over SECONDS: the server up that long since it stored the "
                   "take's last pair (a station that stopped sending; qoq top shows each open take's idle time)")
    d.add_argument("--dry-run", action="store_true", help="say what would be discarded, discard nothing")
    d.set_defaults(func=cmd_discard)


def _ids(a: argparse.Namespace) -> list[str]:
    from qoq.indexer.errors import InvalidInput

    ids = list(a.ids)
    if a.from_file:
        try:
            text = sys.stdin.read() if a.from_file == "-" else open(a.from_file, encoding="utf-8").read()
        except (OSError, UnicodeDecodeError) as e:
            raise InvalidInput(f"--from {a.from_file}: {getattr(e, 'strerror', None) or e}") from None
        ids += [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not ids and a.idle_over is None:
        raise InvalidInput("name the trajectory ids to discard (or --from FILE, or --idle-over SECONDS)")
    return list(dict.fromkeys(ids))  # (each once, in the order given)


def cmd_discard(a: argparse.Namespace) -> int:
    import grpc

    named = _ids(a)  # (before a 10 s wait for a server)
    client = connection.connect(a)
    failed = 0
    try:
        idle: list[str] = []
        if a.idle_over is not None:
            try:
                idle = _idle_takes(client, a.idle_over, set(named))
            except grpc.RpcError as e:
                code = e.code().name
                print(f"qoq discard: error: the ranking (for --idle-over): server answered {code}: "
                      f"{(e.details() or '').strip()[:300]}", file=sys.stderr)
                if code in _FATAL or not named:
                    if named:
                        print(f"qoq discard: {len(named)} more not tried", file=sys.stderr)
                    return 2
                failed += 1  # (the named ids go on)
            if not named and not idle:
                print(f"no open take has been idle over {a.idle_over:g} s", flush=True)
        # a named id goes whatever it is; one chosen for its idle time only if it still is, as the server takes it
        todo = [(tid, 0.0) for tid in named] + [(tid, a.idle_over) for tid in idle]
        for i, (tid, over) in enumerate(todo):
            try:
                t = client.get_trajectory(tid).trajectory
                if a.dry_run:
                    if over and (t.finished or not t.HasField("idle_s") or t.idle_s <= over):
                        print(f"kept {tid}: no longer idle over {over:g} s", flush=True)
                    else:
                        print(f"would discard {tid}: {_what(t)}", flush=True)
                    continue
                r = client.discard(tid, if_idle_over_s=over)
            except grpc.RpcError as e:
                code, why = e.code().name, (e.details() or "").strip()
                if over and code == "FAILED_PRECONDITION":  # (a pair came, or it finished, since the ranking)
                    print(f"kept {tid}: {why[:300]}", flush=True)
                    continue
                print(f"qoq discard: error: {tid}: server answered {code}: {why[:300]}", file=sys.stderr)
                failed += 1
                if code in _FATAL:
                    left = len(todo) - i - 1
                    if left:
                        print(f"qoq discard: {left} more not tried", file=sys.stderr)
                    return 2
                continue
            print(f"discarded {tid}: {_what(t, r.n_pairs)}; now {r.n_trajectories} trajectories ranked, budget {r.budget}",
                  flush=True)
    finally:
        client.close()
    return 2 if failed else 0


def _idle_takes(client, over: float, named: set[str]) -> list[str]:
    """The open takes idle over ``over`` seconds in the server's ranking (by id), but those named."""
    from qoq.indexer.errors import InvalidInput

    open_ = [t for t in client.ranking() if not t.finished]
    if any(not t.HasField("idle_s") for t in open_):
        raise InvalidInput("--idle-over: the server does not report idle times (it predates TrajectoryScore.idle_s); "
                           "name the ids to discard")
    return sorted(t.trajectory_id for t in open_ if t.idle_s > over and t.trajectory_id not in named)


def _what(t, n_pairs: int | None = None) -> str:
    idle = f" (idle {idle_text(t.idle_s)})" if t.HasField("idle_s") else ""
    state = "finished" if t.finished else f"still open{idle}: its station's next pair is refused"
    return f"{t.n_pairs if n_pairs is None else n_pairs} pairs, {state}, score {t.score:+.5f}, was rank {t.rank}"
