"""What every benchmark script shares: its command line's description, and its results file --
checked before minutes of measuring (a missing folder or an unwritable one used to fail only at
the end), written as strict JSON (NaN as null) by temp file + rename."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from qoq.indexer.storage import write_json_atomic


def parser(doc: str | None) -> argparse.ArgumentParser:
    """An ArgumentParser described by the first paragraph of the script's docstring (the first line
    alone cut sentences in half)."""
    first = (doc or "").strip().split("\n\n")[0]
    return argparse.ArgumentParser(description=" ".join(first.split()))


def prepare(out: str | os.PathLike) -> Path:
    """``out``'s folder exists and is writable, and ``out`` is not a folder; else SystemExit, at once."""
    out = Path(out)
    if out.is_dir():
        raise SystemExit(f"{out} is a folder: give the path of the results file")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(out.parent, os.W_OK):
        raise SystemExit(f"{out.parent} is not writable")
    return out


def write(out: str | os.PathLike, results: object) -> Path:
    out = prepare(out)
    write_json_atomic(out, results, fsync=False)
    return out
