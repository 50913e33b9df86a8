"""An index of one's own policy records its code's digest: the config hash covers checkpoint, layers and
projector, not code, so a load after the loss was edited gave other gradients under the same hash without
a word. Now it warns, naming the module."""
from __future__ import annotations

import logging

from conftest import LINEAR_POLICY, synthetic_trajectories
from qoq.indexer.config import ProjectorConfig
from qoq.indexer.engine import Engine
from qoq.indexer.policies.registry import build, save_checkpoint


def _warned(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "is not what it was" in r.getMessage()]


def test_a_load_after_the_policy_code_changed_warns_naming_the_module(tmp_path, monkeypatch, caplog):
    (tmp_path / "code_policy_mod.py").write_text(LINEAR_POLICY)
    (tmp_path / "ck.bin").write_bytes(b"weights")
    monkeypatch.syspath_prepend(str(tmp_path))
    eng = Engine.create("code_policy_mod:make", tmp_path / "ck.bin")
    eng.add_validation(synthetic_trajectories(2, obs_dim=5, act_dim=2))
    eng.save(tmp_path / "ix")
    assert set(eng.index.meta["policy_code"]) == {"code_policy_mod"}
    with caplog.at_level(logging.WARNING):
        Engine.load(tmp_path / "ix")
    assert not _warned(caplog)  # the same code: no word
    (tmp_path / "code_policy_mod.py").write_text(LINEAR_POLICY.replace("** 2", "** 4"))  # the loss edited
    with caplog.at_level(logging.WARNING):
        again = Engine.load(tmp_path / "ix")
    (msg,) = _warned(caplog)
    assert "code_policy_mod (" in msg and "rebuild" in msg and str(tmp_path / "ix") in msg
    assert again.config_hash == eng.config_hash  # (what the hash could not tell)


def test_a_built_in_policy_records_no_code_and_an_old_index_loads_without_a_word(tmp_path, caplog):
    ck = save_checkpoint(build("mlp", obs_dim=5, action_dim=2, hidden=8, seed=0), tmp_path / "mlp.pt")
    eng = Engine.create("mlp", ck, projector=ProjectorConfig(64))
    eng.add_validation(synthetic_trajectories(2, obs_dim=5, act_dim=2))
    assert eng.index.meta["policy_code"] == {}
    del eng.index.meta["policy_code"]  # as an index written before the digest was recorded
    eng.save(tmp_path / "ix")
    with caplog.at_level(logging.WARNING):
        Engine.load(tmp_path / "ix")
    assert not _warned(caplog)
