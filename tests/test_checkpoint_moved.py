"""An index records where its checkpoint lay relative to it: a project folder copied or moved whole (index and
checkpoint together) loads without --checkpoint; the digest still decides whether it is the same checkpoint."""
from __future__ import annotations

import logging
import subprocess
import sys

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.errors import ConfigMismatch, InvalidInput
from server_fixtures import build_artefacts


@pytest.fixture
def moved(tmp_path):
    """A project folder (policy.pt, index/, archive.zarr) moved to another path: the recorded one is gone."""
    art = build_artefacts(tmp_path / "proj")
    (tmp_path / "proj").rename(tmp_path / "elsewhere")
    return art, tmp_path / "elsewhere"


def test_a_project_moved_whole_loads_its_checkpoint_from_beside_the_index(moved, caplog):
    art, new = moved
    with caplog.at_level(logging.WARNING, logger="qoq.indexer.snapshot"):
        eng = Engine.load(new / "index")
    assert eng.checkpoint == str(new / "policy.pt")
    assert f"using {new / 'policy.pt'}, where it lies relative to the index" in caplog.text
    ref = Engine.load(new / "index", checkpoint=str(new / "policy.pt"))  # (the same engine, named explicitly)
    t = art.trajectories[0]
    np.testing.assert_array_equal(eng.featurize([t]).vectors, ref.featurize([t]).vectors)
    eng.save(new / "index2")  # (saved again: relative to its new home, and absolute there)
    assert Engine.load(new / "index2").checkpoint == str(new / "policy.pt")


def test_without_the_checkpoint_beside_it_the_error_names_both_places(moved):
    _, new = moved
    (new / "policy.pt").unlink()
    with pytest.raises(InvalidInput, match=r"is missing, nor at .*elsewhere/policy\.pt, where it lay relative to the "
                                           r"index \(pass --checkpoint\)"):
        Engine.load(new / "index")


def test_another_checkpoint_at_that_place_is_refused_by_its_digest(moved, tmp_path):
    _, new = moved
    import torch

    from qoq.indexer.policies import load_policy, save_checkpoint

    other = load_policy("mlp", new / "policy.pt")  # (the same shape, one weight changed: another digest)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    save_checkpoint(other, new / "policy.pt")
    with pytest.raises(ConfigMismatch, match="does not match the index"):
        Engine.load(new / "index")


def test_qoq_rank_on_a_moved_project(moved, tmp_path):
    _, new = moved
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "rank", "--index", str(new / "index"), "--archive",
                        str(new / "archive.zarr"), "--out", str(tmp_path / "r.csv")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "where it lies relative to the index" in r.stderr and (tmp_path / "r.csv").exists()


def test_a_served_project_moved_whole_with_its_store_serves_again(tmp_path):
    from qoq.indexer.index import ValidationIndex
    from qoq.server.core import LiveScorer

    art = build_artefacts(tmp_path / "proj")
    sc = LiveScorer(Engine.load(art.index), str(tmp_path / "proj" / "store"))
    for t in art.trajectories[:3]:
        [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])]
    before = sc.ranking()[0]
    sc.close()
    (tmp_path / "proj").rename(tmp_path / "elsewhere")
    new = tmp_path / "elsewhere"
    sc = LiveScorer(Engine.load(new / "index"), str(new / "store"))
    try:
        assert [(r.trajectory_id, r.score) for r in sc.ranking()[0]] == [(r.trajectory_id, r.score) for r in before]
        sc.add_validation("positive", art.validation[2])  # (a snapshot of the store's index: where it is now)
    finally:
        sc.close()
    assert ValidationIndex.read_meta(new / "store" / "index")["checkpoint"] == str(new / "policy.pt")


def _retrain(path) -> None:
    """Another checkpoint at ``path``: the same shape, one weight changed (another digest)."""
    import torch

    from qoq.indexer.policies import load_policy, save_checkpoint

    other = load_policy("mlp", path)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    save_checkpoint(other, path)


def test_a_copied_project_uses_its_own_checkpoint_after_the_original_is_retrained(tmp_path, caplog):
    """Both places hold a checkpoint: the copy's own (its digest the index's) wins, not the recorded original
    (which, retrained since, made the copy fail to load)."""
    import shutil

    build_artefacts(tmp_path / "proj")
    shutil.copytree(tmp_path / "proj", tmp_path / "copy")
    assert Engine.load(tmp_path / "copy" / "index").checkpoint == str(tmp_path / "copy" / "policy.pt")
    _retrain(tmp_path / "proj" / "policy.pt")
    with caplog.at_level(logging.WARNING, logger="qoq.indexer.snapshot"):
        eng = Engine.load(tmp_path / "copy" / "index")
    assert eng.checkpoint == str(tmp_path / "copy" / "policy.pt")
    assert "is not the one this index was built with; using" in caplog.text
    with pytest.raises(ConfigMismatch, match="does not match the index"):  # (the original's own index: refused)
        Engine.load(tmp_path / "proj" / "index")
    _retrain(tmp_path / "copy" / "policy.pt")  # (neither is the index's: the error names both)
    with pytest.raises(ConfigMismatch, match=r"digest differs.*; nor is .*copy/policy\.pt, where it lay relative"):
        Engine.load(tmp_path / "copy" / "index")


def test_an_index_saved_through_a_symlink_records_the_checkpoint_from_where_it_ends_up(tmp_path):
    import json

    art = build_artefacts(tmp_path / "proj")
    (tmp_path / "disk" / "deep").mkdir(parents=True)
    link = tmp_path / "proj" / "index2"
    link.symlink_to(tmp_path / "disk" / "deep", target_is_directory=True)
    Engine.load(art.index).save(link)
    meta = json.loads((link / "index.json").read_text())["meta"]
    assert meta["checkpoint_from_index"] == "../policy.pt"
    (tmp_path / "proj").rename(tmp_path / "moved")
    assert Engine.load(tmp_path / "moved" / "index2").checkpoint == str(tmp_path / "moved" / "policy.pt")


def test_a_relative_path_written_on_windows_reads_on_posix(moved):
    from qoq.indexer.snapshot import recorded_checkpoint

    art, new = moved
    meta = dict(Engine.load(new / "index").index.meta)
    meta["checkpoint"], meta["checkpoint_from_index"] = "C:\\gone\\policy.pt", "..\\policy.pt"
    assert recorded_checkpoint(new / "index", meta) == str(new / "policy.pt")
