"""``qoq store``: a pair store on the server's disk, looked at (``info``: also while a server serves it) or
compacted (``compact``: a copy without the rows of discarded takes, for a store no server holds)."""
from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("store", help="pair store commands: what one holds, compacting one")
    cmds = s.add_subparsers(dest="store_cmd", required=True, metavar="COMMAND")
    i = cmds.add_parser("info", help="what a pair store holds: pairs, trajectories, validation set, disk by part "
                        "(reads its last commit; takes no lock: a server may be serving it)")
    i.add_argument("--store", required=True, help="the store's folder (qoq serve --store)")
    i.add_argument("--json", action="store_true", help="print it as one JSON object")
    i.set_defaults(func=cmd_info)
    c = cmds.add_parser("compact", help="copy a store without the rows of its discarded trajectories (the disk "
                        "they hold), for a store no server holds")
    c.add_argument("--store", required=True, help="the store's folder (stop its server first); it is not changed, but "
                   "for what a server's start does too (a log a crash left is folded in)")
    c.add_argument("--out", required=True, help="the compacted store's folder: new, or an empty folder. Serve it with "
                   "qoq serve --store OUT; remove the old store once it is checked")
    c.set_defaults(func=cmd_compact)


def _size(n: int) -> str:
    for unit, scale in (("GB", 1 << 30), ("MB", 1 << 20), ("KB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def cmd_info(a: argparse.Namespace) -> int:
    from qoq.server.storeinfo import store_info

    info = store_info(a.store)
    if a.json:
        print(json.dumps(info.to_dict(), indent=2))
        return 0
    served = ("no process here holds it" if info.served_by is None
              else f"held by pid {info.served_by} (a server, or a compaction)" if info.served_by
              else "held by a server, or a compaction")
    print(f"pair store {info.path} ({info.format}; {served})")
    print(f"  config hash {info.config_hash}; vectors of dim {info.dim}; obs {info.obs_dim or '-'}, "
          f"action {info.action_dim or '-'}")
    print(f"  {info.pairs:,} stored pairs; {info.trajectories:,} trajectories ({info.finished:,} finished, "
          f"{info.open:,} open); {info.discarded:,} discarded")
    v = info.validation
    print("  validation snapshot: " + (f"{v['positive']} positive, {v['negative']} negative trajectories" if v else
                                       "none readable now (none yet, or a server is writing one)"))
    total = sum(info.bytes.values()) + info.log_bytes
    parts = ", ".join(f"{k} {_size(v)}" for k, v in info.bytes.items() if v)
    print(f"  on disk {_size(total)}: {parts}" + (f", write-ahead log {_size(info.log_bytes)}" if info.log_bytes else ""))
    if info.log_bytes:
        print("  (pairs in the write-ahead log are not counted above: a server is running, or one stopped "
              "uncleanly; its next start folds them in)")
    if info.discarded_pairs:
        share = info.discarded_pairs / info.pairs
        print(f"  {info.discarded_pairs:,} stored pairs ({share:.0%}) belong to discarded trajectories: "
              + (f"qoq store compact frees about {_size(info.freed_bytes)}" if info.freed_bytes else
                 "qoq store compact frees little (they fill less than one of each column's chunks of rows)"))
    return 0


def cmd_compact(a: argparse.Namespace) -> int:
    from tqdm import tqdm

    from qoq.server.compact import compact

    with tqdm(desc="compacting", unit=" pairs", unit_scale=True, file=sys.stderr, leave=False) as bar:
        def step(done: int, total: int) -> None:
            bar.total = total
            bar.update(done)

        r = compact(a.store, a.out, progress=step)
    dropped = r.pairs_before - r.pairs_after
    print(f"compacted {a.store} into {a.out}: {r.pairs_after:,} of {r.pairs_before:,} stored pairs kept, the "
          f"{dropped:,} stored pairs of {r.dropped_trajectories:,} discarded trajectories dropped; on disk "
          f"{_size(r.bytes_before)} -> {_size(r.bytes_after)}")
    if r.maxes_recomputed:
        print("(the store's scores were not its validation snapshot's -- a validation change a crash cut short -- "
              "and were computed again, as a server's start would have)")
    print(f"serve it with: qoq serve --store {a.out} --index ...; remove {a.store} once it is checked")
    return 0
