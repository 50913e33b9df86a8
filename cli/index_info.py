"""``qoq index info``: what a validation index holds (config hash, policy, layers, k, the validation sets) and
whether its policy checkpoint is where it says, and the one it was built with."""
from __future__ import annotations

import argparse
import json


def register(ix: argparse._SubParsersAction) -> None:
    i = ix.add_parser("info", help="what an index holds, and whether its policy checkpoint is found and matches")
    i.add_argument("--index", required=True, help="index directory (qoq index build's, or a pair store's STORE/index)")
    i.add_argument("--json", action="store_true", help="print it as one JSON object")
    i.add_argument("--no-hash", dest="hashing", action="store_false",
                   help="hash neither the checkpoint nor the FAISS files (large ones take a while) to tell whether "
                   "each is the one the index was built with")
    i.add_argument("--ids", action="store_true", help="also list the validation sets' trajectory ids")
    i.set_defaults(func=cmd_index_info)


def cmd_index_info(a: argparse.Namespace) -> int:
    from qoq.indexer.index_info import index_info

    info = index_info(a.index, hashing=a.hashing)
    if a.json:
        if not a.ids:
            for s in info["validation"].values():
                s.pop("ids")
        print(json.dumps(info, indent=2))
        return 0
    def said(v: object) -> str:
        return "unknown" if v is None or v == "" else str(v)

    k = info["proj_dim"]
    print(f"index {info['path']} (config hash {said(info['config_hash'])})")
    print(f"  policy {said(info['policy'])}, loss {said(info['loss'])}, history {said(info['history'])}; obs "
          f"{said(info['obs_dim'])}, action {said(info['action_dim'])}"
          + (f"; obs keys {','.join(info['obs_keys'])}" if info["obs_keys"] else ""))
    layers = info["layers"]
    shown = ", ".join(layers[:6]) + (f", ... ({len(layers)} patterns)" if len(layers) > 6 else "")
    n = info["n_params"]
    print(f"  layers: {shown or 'unknown'}" + (f" -- {n:,} gradient parameters" if isinstance(n, int) else ""))
    print("  features: " + (f"OPORP k = {k} (seed {said(info['projector_seed'])}, {said(info['binning'])} bins)" if k
                            else f"exact gradients (dim {said(info['dim'])})") + f"; search {info['search']}")
    built = info["torch"]
    if built and built != _torch_version():
        print(f"  built with torch {built}, this is torch {_torch_version() or '(not installed)'}: if it draws "
              "another OPORP projection from the seed, loading the index refuses it (use that torch, or rebuild)")
    for w, s in info["validation"].items():
        print(f"  {w} validation set: {s['trajectories']} trajectories, {s['vectors']:,} pair vectors"
              + (f": {', '.join(s['ids'])}" if a.ids and s["ids"] else ""))
    ck = info.get("checkpoint")
    if ck:
        moved = "" if ck["path"] == ck["recorded"] else f" (recorded at {ck['recorded']}; found beside the index)"
        state = ("MISSING: qoq rank / serve need --checkpoint where it is now" if not ck["exists"]
                 else "the one it was built with" if ck["matches"]
                 else "NOT the one it was built with (its digest differs: retrained or replaced; the index refuses "
                      "it -- rebuild the index, or point --checkpoint at the original)" if ck["matches"] is False
                 else "not checked")
        print(f"  checkpoint {ck['path']}{moved}: {state}")
    files = info.get("files")
    if files:
        bad = {n: st for n, st in files.items() if st != "ok"}
        print("  FAISS files: " + (f"all {len(files)} match the manifest" if not bad else
                                   "; ".join(f"{n} {st}" for n, st in bad.items()) + " -- the index refuses to load: "
                                   "rebuild it, or restore the files"))
    snap = info["store_snapshot"]
    if snap:
        print(f"  a pair store's validation snapshot (store {snap['store_id'] or '?'}, version {snap['version']})")
    return 0


def _torch_version() -> str | None:
    from importlib import metadata

    try:
        import sys

        mod = sys.modules.get("torch")
        return mod.__version__ if mod is not None else metadata.version("torch")
    except metadata.PackageNotFoundError:
        return None
