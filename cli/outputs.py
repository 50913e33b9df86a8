"""What the commands check of the paths they write before any work, and the notes they print about what a
write replaces: shared by the offline commands, the harness and ``qoq top --out``."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence


def note(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def holds_files(path: str | Path) -> bool:
    """``path`` is a folder with something in it (what replacing it would lose)."""
    p = Path(path)
    return p.is_dir() and any(p.iterdir())


def file_out(outputs: Sequence[str | Path | None], inputs: Sequence[str | Path | None] = (),
              archives: Sequence[str | Path | None] = (), may_write_into: Path | None = None) -> None:
    """Before any work: each output file path is not a folder, can be written, is none of the
    ``inputs`` and ``archives`` and lies in no ``inputs`` folder (an index, a checkpoint folder); in an
    ``archives`` folder (a dataset) it may only be a new file (``qoq rank --out train.hdf5`` replaced the
    archive it had just scored; ``--scores-out`` could replace a dataset's file). ``may_write_into`` is
    the one existing path inside an archive that may be written (its own write-back file)."""
    from qoq.indexer.errors import InvalidInput

    for p in outputs:
        if not p:
            continue
        out = Path(p)
        if out.is_dir():
            raise InvalidInput(f"{p} is a directory: give the path of a file to write")
        res = out.resolve()
        for i, strict in [(i, True) for i in inputs] + [(i, False) for i in archives]:
            src = Path(i).resolve() if i else None
            if src is None or res == may_write_into or not (res == src or res.is_relative_to(src)):
                continue
            if res == src or strict or res.exists():
                where = "is" if res == src else "would replace a file of" if res.exists() else "is inside"
                raise InvalidInput(f"{p} {where} {src}, an input of this command: choose another output path")
        probe_writable(p)


def probe_writable(p: str | Path) -> None:
    """``p`` can be created: its nearest existing folder is a folder and takes a file (a probe, not
    ``os.access``, which says yes to root everywhere). Checked before the work: a rank of 60,000 pairs
    ended in ``No such file or directory: '/proc/.r.csv.tmp'``, a training in ``File exists``."""
    import tempfile

    from qoq.indexer.errors import InvalidInput

    parent = next((q for q in Path(p).resolve().parents if q.exists()), None)
    if parent is None:
        return
    if not parent.is_dir():
        raise InvalidInput(f"{p}: {parent} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=parent, prefix=".qoq-probe-"):
            pass
    except OSError as e:
        raise InvalidInput(f"{p}: cannot write in {parent} ({e.strerror or e})") from None


def store_summary(path: str) -> str:
    """What a QoQ zarr store holds, in words (what replacing it loses)."""
    import zarr

    try:
        root = zarr.open_group(path, mode="r")
        n = root["meta/episode_ends"].shape[0]
        extras = [what for key, what in (("meta/success", "success labels"), ("data/context", "contexts"))
                  if key in root]
    except Exception:  # noqa: BLE001 -- a damaged store is replaced all the same (check_replaceable passed)
        return "unreadable"
    return f"{n} trajectories" + (f", with {' and '.join(extras)}" if extras else "")


def check_output(out: str, check_replaceable, *inputs: str | None) -> None:
    """Before any work: ``out`` may be replaced (``check_replaceable``), holds none of the inputs and lies in
    no input folder (``qoq import t.zarr t.zarr/inner.zarr`` wrote a store into the dataset it read)."""
    from qoq.indexer.errors import InvalidInput

    check_replaceable(out)
    dst = Path(out).resolve()
    for p in inputs:
        if p and Path(p).resolve() != dst and Path(p).resolve().is_relative_to(dst):
            raise InvalidInput(f"{p} is inside {out}, which would be replaced: choose another output path")
        if p and Path(p).is_dir() and Path(p).resolve() != dst and dst.is_relative_to(Path(p).resolve()):
            raise InvalidInput(f"{out} is inside {p}, an input of this command: choose another output path")
    probe_writable(out)
