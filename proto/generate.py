"""Regenerate the committed gRPC stubs: ``python proto/generate.py [--out DIR]``.

Runs ``grpc_tools.protoc --python_out --pyi_out --grpc_python_out`` on ``proto/qoq/v1/qoq.proto``
and rewrites the generated grpc module's import (``from qoq.v1 import qoq_pb2``) to the package
root (``from qoq.proto.qoq.v1 import qoq_pb2``), so the stubs work under the single ``qoq`` root.
"""
from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parent
PROTOS = ["qoq/v1/qoq.proto"]
GENERATED = ["qoq/v1/qoq_pb2.py", "qoq/v1/qoq_pb2.pyi", "qoq/v1/qoq_pb2_grpc.py"]


def _rewrite(text: str) -> str:
    return re.sub(r"^from qoq\.v1 import (\w+)", r"from qoq.proto.qoq.v1 import \1", text, flags=re.M)


def generate(out_dir: str | Path = PROTO_ROOT) -> list[Path]:
    """Generate the stubs under ``out_dir`` (``out_dir/qoq/v1/...``); returns the files written."""
    from grpc_tools import protoc

    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory() as tmp:
        args = ["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"--python_out={tmp}", f"--pyi_out={tmp}",
                f"--grpc_python_out={tmp}", *[str(PROTO_ROOT / p) for p in PROTOS]]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed: {' '.join(args)}")
        written = []
        for rel in GENERATED:
            text = (Path(tmp) / rel).read_text()
            if rel.endswith("_grpc.py"):
                text = _rewrite(text)
            dst = out_dir / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(text)
            written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(PROTO_ROOT), help="root to write qoq/v1/*.py into (default: proto/)")
    a = p.parse_args(argv)
    for f in generate(a.out):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
