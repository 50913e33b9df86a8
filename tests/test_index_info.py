"""``qoq index info``: what an index holds, and whether its checkpoint is found and is the one it was built with."""
from __future__ import annotations

import json
import shutil

from qoq.cli.main import main
from qoq.indexer.engine import Engine
from qoq.indexer.index_info import index_info
from server_fixtures import artefacts  # noqa: F401


def test_info_says_what_the_index_holds(artefacts, capsys):  # noqa: F811
    eng = Engine.load(artefacts.index)
    info = index_info(artefacts.index)
    assert info["config_hash"] == eng.config_hash and info["dim"] == eng.featurizer.dim == info["proj_dim"] == 256
    assert info["layers"] == list(eng.featurizer.config.layers) and info["policy"] == "mlp"
    assert info["validation"]["positive"]["ids"] == sorted(t.trajectory_id for t in artefacts.validation[:2])
    assert info["validation"]["positive"]["vectors"] == sum(len(t) for t in artefacts.validation[:2])
    assert info["checkpoint"]["matches"] is True and info["store_snapshot"] is None
    assert main(["index", "info", "--index", str(artefacts.index)]) == 0
    out = capsys.readouterr().out
    assert f"config hash {eng.config_hash}" in out and "OPORP k = 256" in out and "the one it was built with" in out
    assert main(["index", "info", "--index", str(artefacts.index), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["validation"]["positive"]["trajectories"] == 2 and "ids" not in got["validation"]["positive"]


def test_a_checkpoint_moved_with_it_replaced_or_missing_is_told(artefacts, tmp_path, capsys):  # noqa: F811
    proj = tmp_path / "proj"
    proj.mkdir()
    shutil.copytree(artefacts.index, proj / "index")
    shutil.copy(artefacts.checkpoint, proj / "policy.pt")  # (copied together: found beside the index)
    info = index_info(proj / "index")
    assert info["checkpoint"]["path"] == str(proj / "policy.pt") and info["checkpoint"]["matches"] is True
    assert main(["index", "info", "--index", str(proj / "index")]) == 0
    assert "found beside the index" in capsys.readouterr().out
    (proj / "policy.pt").write_bytes(b"retrained")  # (beside it another: the recorded one, still there, is used)
    info = index_info(proj / "index")
    assert info["checkpoint"]["path"] == str(artefacts.checkpoint) and info["checkpoint"]["matches"] is True
    saved = artefacts.checkpoint.read_bytes()
    try:
        artefacts.checkpoint.rename(tmp_path / "away.pt")  # (the recorded one gone: the one beside it, retrained)
        assert main(["index", "info", "--index", str(proj / "index")]) == 0
        assert "NOT the one it was built with" in capsys.readouterr().out
        (proj / "policy.pt").unlink()
        assert main(["index", "info", "--index", str(proj / "index")]) == 0
        assert "MISSING" in capsys.readouterr().out
        assert main(["index", "info", "--index", str(proj / "index"), "--no-hash", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["checkpoint"]["exists"] is False
    finally:
        (tmp_path / "away.pt").rename(artefacts.checkpoint)
    assert artefacts.checkpoint.read_bytes() == saved


def test_a_folder_that_is_no_index_is_an_error(tmp_path, capsys):
    assert main(["index", "info", "--index", str(tmp_path)]) == 2
    assert "not a QoQ index" in capsys.readouterr().err


def test_a_stores_snapshot_says_whose_it_is(artefacts, tmp_path):  # noqa: F811
    from qoq.server.core import LiveScorer

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    sc.close()
    snap = index_info(tmp_path / "store" / "index")["store_snapshot"]
    state = json.loads((tmp_path / "store" / "state.json").read_text())
    assert snap == {"store_id": state["store_id"], "version": state["maxes_version"]}


def _edited(src, dst, edit):
    shutil.copytree(src, dst)
    m = json.loads((dst / "index.json").read_text())
    edit(m)
    (dst / "index.json").write_text(json.dumps(m))
    return dst


def test_it_changes_nothing_and_reads_no_faiss_file(artefacts, tmp_path, monkeypatch, capsys):  # noqa: F811
    """A served store's snapshot between its two renames (only .index.old there) is left as it lies: a load would
    have moved it back; and the FAISS files are not read (a transformer's exact index: GBs)."""
    import faiss

    (tmp_path / "st").mkdir()
    shutil.copytree(artefacts.index, tmp_path / "st" / ".index.old")
    assert main(["index", "info", "--index", str(tmp_path / "st" / "index")]) == 2
    assert "not a QoQ index" in capsys.readouterr().err
    assert (tmp_path / "st" / ".index.old").is_dir() and not (tmp_path / "st" / "index").exists()
    monkeypatch.setattr(faiss, "read_index", lambda *a: (_ for _ in ()).throw(AssertionError("read a FAISS file")))
    import qoq.indexer.index_info as mod

    monkeypatch.setattr(mod, "file_digest", lambda p: (_ for _ in ()).throw(AssertionError("hashed")))
    info = index_info(artefacts.index, hashing=False)
    assert info["validation"]["positive"]["trajectories"] == 2 and info["checkpoint"]["matches"] is None


def test_old_or_damaged_manifests(artefacts, tmp_path, capsys):  # noqa: F811
    import qoq.cli.index_info as cli_mod

    old = _edited(artefacts.index, tmp_path / "old", lambda m: (m["meta"]["featurizer"]["projector"].pop("binning"),
                                                                m["meta"].__setitem__("torch", "2.0.0")))
    assert index_info(old)["binning"] == "unpadded"
    assert main(["index", "info", "--index", str(old)]) == 0
    out = capsys.readouterr().out
    assert "unpadded bins" in out and "built with torch 2.0.0, this is torch" in out
    assert cli_mod._torch_version() and "2.0.0" not in cli_mod._torch_version()
    bad = _edited(artefacts.index, tmp_path / "bad", lambda m: m["meta"].__setitem__("featurizer", "x"))
    assert main(["index", "info", "--index", str(bad)]) == 2
    assert "corrupt index manifest (meta.featurizer is not an object)" in capsys.readouterr().err
    bare = _edited(artefacts.index, tmp_path / "bare", lambda m: m.pop("meta"))
    assert main(["index", "info", "--index", str(bare)]) == 0
    assert "policy unknown" in capsys.readouterr().out


def test_faiss_files_that_fail_their_digest_are_named(artefacts, tmp_path, capsys):  # noqa: F811
    shutil.copytree(artefacts.index, tmp_path / "ix")
    assert set(index_info(tmp_path / "ix")["files"].values()) == {"ok"}
    assert main(["index", "info", "--index", str(tmp_path / "ix")]) == 0
    assert "FAISS files: all 2 match the manifest" in capsys.readouterr().out
    f = tmp_path / "ix" / "positive.faiss"
    f.write_bytes(f.read_bytes()[:-8] + b"\0" * 8)
    (tmp_path / "ix" / "negative.faiss").unlink()
    assert index_info(tmp_path / "ix")["files"] == {"negative.faiss": "missing", "positive.faiss": "damaged"}
    assert main(["index", "info", "--index", str(tmp_path / "ix")]) == 0
    out = capsys.readouterr().out
    assert "negative.faiss missing; positive.faiss damaged -- the index refuses to load" in out
    assert index_info(tmp_path / "ix", hashing=False)["files"] is None
