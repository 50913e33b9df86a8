"""The featurizer child (server/featproc.py): the same vectors as in process; a child that dies hands
the work back to the server (which featurizes in process) instead of failing pairs."""
from __future__ import annotations

import time

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.history import windows
from server_fixtures import ACT_DIM, OBS_DIM, artefacts_h3  # noqa: F401


def _child(artefacts):
    from qoq.server.featproc import FeaturizerProcess

    eng = Engine.load(artefacts.index)
    f = FeaturizerProcess(artefacts.index, eng.config_hash, eng.featurizer.dim)
    deadline = time.monotonic() + 120
    while not f.ready and not f._failed and time.monotonic() < deadline:
        time.sleep(0.05)
    assert f.ready, "featurizer child did not start"
    return eng, f


def _batch(eng, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, eng.history, OBS_DIM)).astype(np.float32),
            rng.normal(size=(n, ACT_DIM)).astype(np.float32))


def test_the_child_featurizes_as_the_engine_does_also_past_a_pipe_buffer(artefacts_h3):
    eng, f = _child(artefacts_h3)
    try:
        for n, seed in ((1, 0), (3000, 1)):  # 3000 pairs: request and answer both over a 64 KiB pipe buffer
            w, a = _batch(eng, n, seed)
            np.testing.assert_allclose(f.featurize_windows(w, a), eng.featurize_windows(w, a), atol=1e-6)
    finally:
        f.close()


def test_a_dead_child_leaves_the_scorer_featurizing_in_process(artefacts_h3, tmp_path):
    """kill -9 of the child: its next call answers None (no exception), it takes no more calls, and the
    scorer's pairs are featurized in process -- every score the offline one."""
    from qoq.server.core import LiveScorer

    eng, f = _child(artefacts_h3)
    f.proc.kill()
    f.proc.wait()
    assert f.featurize_windows(*_batch(eng, 4, 0)) is None and not f.ready
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"), featurizer=f)
    t = artefacts_h3.trajectories[0]
    try:
        got = [fu.result(60) for fu in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])]
        want = eng.score_vectors(eng.featurize_windows(windows(t.obs, 3), t.action))
        np.testing.assert_allclose([r.score for r in got], want, atol=1e-6)
    finally:
        sc.close()
