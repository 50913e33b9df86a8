"""``qoq top``: the server's live ranking, shown (once, or every ``--watch`` seconds) or written to a file
(``--out``: the table ``qoq rank --out`` writes, so the rows of a live server and of an offline ranking read
the same). Imports no torch."""
from __future__ import annotations

import argparse
import sys
import time

from . import connection
from .argtypes import nonneg_int, positive_float

SHOWN = 20  # rows shown when -n is not given (--out writes them all)


def register(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("top", help="show the server's current ranking, or write it to a file")
    connection.client_args(t)
    t.add_argument("-n", "--top", type=nonneg_int, help=f"how many (0: all; default {SHOWN}, all with --out)")
    t.add_argument("--watch", type=positive_float, help="refresh every SECONDS (a server down or restarting is "
                   "waited for; a refused TLS handshake ends it, exit 2)")
    t.add_argument("--finished-only", action="store_true", help="only trajectories whose recording has finished")
    t.add_argument("--by-station", action="store_true", help="rank the stations instead: each station's takes "
                   "(as the server recorded which station sent a take's first pair), how many are finished and in the "
                   "budget, their mean score and best rank; best mean first")
    t.add_argument("--out", metavar="FILE", help="write the ranking to FILE instead of showing it: .csv or .parquet, "
                   "trajectory_id,score,rank,n_pairs,selected as qoq rank --out writes it (selected: in the "
                   "server's budget; rank: in the whole ranking); replaced atomically at each --watch refresh")
    t.set_defaults(func=cmd_top)


def _check_out(path: str) -> None:
    """Before the server is asked: a table QoQ can write there (not a folder, not a user's file)."""
    from qoq.indexer.formats.scores import check_scores_path, check_scores_target

    from .outputs import file_out

    file_out([path])
    check_scores_path(path)
    check_scores_target(path)


class _Row:
    """A ListTrajectories entry as the scores table takes it (``selected``: in the server's budget)."""

    def __init__(self, t) -> None:
        self.trajectory_id, self.score, self.rank, self.n_pairs = t.trajectory_id, t.score, t.rank, t.n_pairs
        self.selected = t.in_budget


def _write(path: str, total: int, budget: int, entries: list, finished_only: bool) -> str:
    from qoq.indexer.formats.scores import write_scores_table

    write_scores_table(path, [_Row(t) for t in entries])
    kept = sum(t.in_budget for t in entries)
    open_ = 0 if finished_only else sum(not t.finished for t in entries)
    still = f"; {open_} still being recorded, which --finished-only leaves out" if open_ else ""
    return f"{total} trajectories, budget {budget}: wrote {len(entries)} to {path} ({kept} in the budget){still}"


def _sleep(seconds: float) -> None:
    """``time.sleep`` in steps of 0.5 s: Python runs a signal handler in the main thread only once it wakes, so
    a Ctrl-C the kernel handed to another thread waited out a whole ``--watch 30``."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(0.5, left))


def cmd_top(a: argparse.Namespace) -> int:
    import grpc

    from qoq.client.api import reach_hint
    from qoq.indexer.errors import InvalidInput
    from qoq.client.resilient import RETRYABLE

    if a.by_station and (a.out or a.top is not None):
        raise InvalidInput("--by-station ranks the stations by every take: it takes neither -n nor --out")
    top = 0 if a.by_station else a.top if a.top is not None else 0 if a.out else SHOWN
    if a.out:
        _check_out(a.out)  # (before a 10 s wait for a server)
    client = connection.connect(a, None if a.watch else 10.0)  # (a watch waits for a server that is not up yet, as for a restart)
    said, closed, told_closed = None, [], False  # closed: when each answer of a streak of "Socket closed" came
    try:
        while True:
            try:
                total, budget, entries = _ranking_pages(client, top, a.finished_only)
            except grpc.RpcError as e:  # a watch outlives a server restart; a single look says what happened
                why = (e.details() or "").strip()
                tls = bool(a.tls_root or a.tls_cert or a.server_name)
                closed = closed + [_now()] if "socket closed" in why.lower() else []
                if e.code().name == "UNAVAILABLE" and _tls_refusal(e):  # (this command's settings or the server's:
                    print(f"qoq top: error: server answered UNAVAILABLE: {why[:300]}; "  # no retry mends them)
                          f"{reach_hint(tls, bool(a.tls_cert))}", file=sys.stderr)
                    return 2
                if not a.watch or e.code() not in RETRYABLE:
                    raise
                if _closed_for_good(closed) and not told_closed:  # (retried for ever without a word on why; not
                    told_closed = True                             #  an exit: a tunnel to a server down reads so)
                    print(f"{time.strftime('%H:%M:%S')} every connection for {CLOSED_FOR_GOOD_S:g} s was closed "
                          "before an answer: plaintext to a TLS server, no client certificate for one that wants it "
                          "(qoq serve --tls-client-ca), or a tunnel or proxy whose server is down; "
                          f"{reach_hint(tls, bool(a.tls_cert))}", file=sys.stderr, flush=True)
                if why != said:  # (once per reason: a TLS/plaintext mismatch said only UNAVAILABLE, forever)
                    said = why
                    hint = (f"; {reach_hint(tls, bool(a.tls_cert))}" if e.code().name == "UNAVAILABLE"
                            and _unreached(e) else "")  # (not for a server that answered: out of service)
                    print(f"{time.strftime('%H:%M:%S')} server answered {e.code().name}: {why[:300]}{hint}",
                          file=sys.stderr, flush=True)
                print(f"{time.strftime('%H:%M:%S')} server answered {e.code().name}: retrying in {a.watch:g} s",
                      file=sys.stderr, flush=True)
                _sleep(a.watch)
                continue
            closed, told_closed = [], False  # (a streak ends at an answer: restarts apart are no streak)
            if a.out:
                try:
                    if a.watch:  # (a file put at the path since the last refresh is a user's, not ours to replace)
                        _check_out(a.out)
                    said_out = _write(a.out, total, budget, entries, a.finished_only)
                except (OSError, InvalidInput) as e:  # (a watch goes on: the next refresh writes it again)
                    if not a.watch:
                        raise
                    why = e.strerror or e if isinstance(e, OSError) else e
                    said_out = f"qoq top: error: could not write {a.out}: {why} (again in {a.watch:g} s)"
                    print(f"{time.strftime('%H:%M:%S')} {said_out}", file=sys.stderr, flush=True)
                else:
                    print(f"{time.strftime('%H:%M:%S')} {said_out}" if a.watch else said_out, flush=True)
                if not a.watch:
                    return 0
                _sleep(a.watch)
                continue
            if a.watch and sys.stdout.isatty():  # (a log file gets the tables one after another)
                print("\033[2J\033[H", end="")
            if a.by_station:
                _print_stations(total, budget, entries)
            else:
                _print_ranking(total, budget, entries)
            sys.stdout.flush()
            if not a.watch:
                return 0
            _sleep(a.watch)
    finally:
        client.close()


UNKNOWN_STATION = "(unknown)"  # a take whose station the server did not record (an older server or store)


def _print_ranking(total: int, budget: int, entries: list) -> None:
    print(f"{total} trajectories, budget {budget} (* = in the budget, F = finished; idle: an open one's time "
          "since its last pair)")
    width = max((len(t.station) for t in entries), default=0)
    station = f"{'station':<{max(width, 7)}}  " if width else ""
    print(f"{'rank':>5} {'score':>10} {'pairs':>6} {'idle':>7}  {'':2} {station}trajectory")
    for t in entries:
        mark = "*" if t.in_budget else " "
        idle = "" if t.finished else idle_text(t.idle_s) if t.HasField("idle_s") else "?"  # (an older server)
        at = f"{(t.station or '-'):<{max(width, 7)}}  " if width else ""
        print(f"{t.rank:5d} {t.score:+10.5f} {t.n_pairs:6d} {idle:>7}  {mark}{'F' if t.finished else ' '} "
              f"{at}{t.trajectory_id}")


def station_rows(entries: list) -> list[dict]:
    """Per station (``UNKNOWN_STATION`` for takes without one): takes, finished, in the budget, mean of the takes'
    scores (NaN scores, takes with no pair scored, left out of it), best rank; best mean first."""
    import math

    by: dict[str, dict] = {}
    for t in entries:
        r = by.setdefault(t.station or UNKNOWN_STATION, {"station": t.station or UNKNOWN_STATION, "takes": 0,
                                                         "finished": 0, "in_budget": 0, "scores": [], "best": 0})
        r["takes"] += 1
        r["finished"] += bool(t.finished)
        r["in_budget"] += bool(t.in_budget)
        if not math.isnan(t.score):
            r["scores"].append(t.score)
        if t.rank and (not r["best"] or t.rank < r["best"]):
            r["best"] = t.rank
    rows = []
    for r in by.values():
        scores = r.pop("scores")
        r["mean_score"] = sum(scores) / len(scores) if scores else math.nan
        rows.append(r)
    return sorted(rows, key=lambda r: (math.isnan(r["mean_score"]), -r["mean_score"] if not math.isnan(r["mean_score"])
                                       else 0.0, r["station"]))


def _print_stations(total: int, budget: int, entries: list) -> None:
    rows = station_rows(entries)
    print(f"{total} trajectories from {len(rows)} stations, budget {budget} (mean: of its takes' scores)")
    width = max([len("station")] + [len(r["station"]) for r in rows])
    print(f"{'station':<{width}} {'takes':>6} {'finished':>8} {'in budget':>9} {'mean':>10} {'best rank':>9}")
    for r in rows:
        print(f"{r['station']:<{width}} {r['takes']:6d} {r['finished']:8d} {r['in_budget']:9d} "
              f"{r['mean_score']:+10.5f} {r['best'] or '-':>9}")


def _unreached(e) -> bool:
    """Whether an UNAVAILABLE says the server was not reached (down, restarting, another address) rather than
    what a server answered (out of service after a storage error: only its restart helps)."""
    from qoq.client.api import not_reached

    return not (e.details() or "").strip() or not_reached(e.details() or "")


CLOSED_FOR_GOOD_S = 5.0
_now = time.monotonic  # (a test's clock)


def _closed_for_good(closed: list[float]) -> bool:
    """Whether a server closed every connection before an answer for ``CLOSED_FOR_GOOD_S`` (3 answers at least):
    plaintext to a TLS server, or one that wants a client certificate, reads "Socket closed" for ever (a watch
    retried them without a word on why); a server that goes down says it once, then "Connection refused" -- but
    through a tunnel (ssh -L, kubectl port-forward) a server down reads "Socket closed" too."""
    return len(closed) >= 3 and closed[-1] - closed[0] >= CLOSED_FOR_GOOD_S


def _tls_refusal(e) -> bool:
    from qoq.client.api import handshake_refused

    return handshake_refused(e.details() or "")


def idle_text(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h10m``, ``3d04h``: an open trajectory's time since its last pair."""
    s = int(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


_page = [100]  # entries a ListTrajectories page asks for: halved while a server refuses pages as too large (kept
#                across --watch refreshes, which asked for pages it had refused again at every refresh)


def _ranking_pages(client, top: int, finished_only: bool, page: int | None = None) -> tuple[int, int, list]:
    """``(total, budget, entries)`` of the ranking's first ``top`` (0: all), page by page (a whole ranking
    in one reply passed the message limit of a large server), all of one validation state."""
    from qoq.client.api import paged
    from qoq.client.messages import one_per_trajectory

    import grpc

    page = page or _page[0]
    while True:
        try:
            first, entries = paged(lambda token: client.list_trajectories(
                top_n=top, page_size=page, page_token=token, finished_only=finished_only), "trajectories")
            _page[0] = page
            return first.total, first.budget, one_per_trajectory(entries)
        except grpc.RpcError as e:  # (a server with a small --max-message-mb: pages of fewer entries, its hint says)
            if page == 1 or e.code() != grpc.StatusCode.INVALID_ARGUMENT or "pass page_size" not in (e.details() or ""):
                raise
            page = max(1, page // 2)
