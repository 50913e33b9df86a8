"""The committed stubs are what ``python proto/generate.py`` makes from the .proto."""
from __future__ import annotations

from repo_scripts import ROOT, load_script


def _generator():
    return load_script("proto/generate.py")


def test_committed_stubs_are_fresh(tmp_path):
    gen = _generator()
    for path in gen.generate(tmp_path):
        rel = path.relative_to(tmp_path)
        committed = ROOT / "proto" / rel
        assert committed.exists(), f"{committed} missing: run python proto/generate.py"
        assert committed.read_text() == path.read_text(), f"{committed} is stale: run python proto/generate.py"


def test_grpc_stub_imports_under_qoq_root():
    text = (ROOT / "proto" / "qoq" / "v1" / "qoq_pb2_grpc.py").read_text()
    assert "from qoq.proto.qoq.v1 import qoq_pb2" in text and "\nfrom qoq.v1 import" not in text
    from qoq.proto.qoq.v1 import qoq_pb2, qoq_pb2_grpc

    assert set(qoq_pb2.Pair.DESCRIPTOR.fields_by_name) >= {"trajectory_id", "step", "obs", "action"}
    assert set(qoq_pb2.PairScore.DESCRIPTOR.fields_by_name) >= {"trajectory_id", "step", "score", "running_mean", "n_pairs"}
    assert hasattr(qoq_pb2_grpc, "ScoringStub")
