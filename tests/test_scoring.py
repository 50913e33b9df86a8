import numpy as np
import pytest
import torch

from conftest import synthetic_trajectories
from qoq.indexer.config import ProjectorConfig
from qoq.indexer.engine import Engine
from qoq.indexer.errors import EmptyIndex, InvalidInput
from qoq.indexer.history import StreamWindow, windows
from qoq.indexer.index import ValidationIndex
from qoq.indexer.policies import build, save_checkpoint
from qoq.indexer.scoring import default_budget, pair_scores, rank_trajectories, select_pairs, trajectory_means
from qoq.indexer.train import TrainConfig, train_policy


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("engine")
    train = synthetic_trajectories(10, seed=1)
    val = synthetic_trajectories(3, good=True, seed=2, prefix="val")
    neg = synthetic_trajectories(2, good=False, seed=3, prefix="fail")
    policy = build("transformer", obs_dim=5, action_dim=2, d_model=16, ff=32, history=3)
    train_policy(policy, train, TrainConfig(steps=60, batch_size=64), progress=False)
    ckpt = save_checkpoint(policy, d / "p.pt")
    return d, ckpt, train, val, neg


def _brute_force_gradients(policy, trajs, names, raw=False):
    """Per-pair loss.backward(), flattened over the selected parameters, L2-normalised unless ``raw`` (numpy)."""
    params = dict(policy.named_parameters())
    rows = []
    for t in trajs:
        w = torch.from_numpy(windows(t.obs, policy.history))
        a = torch.from_numpy(t.action)
        for i in range(len(t)):
            policy.zero_grad()
            for p in policy.parameters():
                p.requires_grad_(True)
            policy.per_sample_loss(w[i : i + 1], a[i : i + 1])[0].backward()
            g = np.concatenate([params[n].grad.numpy().ravel() for n in names]).astype(np.float64)
            rows.append(g if raw else g / np.linalg.norm(g))
    return np.stack(rows)


def test_exact_scores_equal_brute_force_eq6_and_trajectory_means(setup):
    d, ckpt, train, val, neg = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(None))
    eng.add_validation(val)
    ranking, scores = eng.rank(train, budget=5)
    feats = eng.featurize(train)
    chunked = eng.score(train, ("max", "mean"), chunk_pairs=30)  # several chunks
    # 30-pair chunks take the small-batch matrix-product path, 240 pairs at once FAISS's search: the same
    # inner products summed in another order, so equal to float32 round-off, not bit for bit
    np.testing.assert_allclose(chunked["max"], scores, rtol=0, atol=1e-6)
    policy = eng.featurizer.policy
    g_tr = _brute_force_gradients(policy, train, eng.featurizer.param_names)
    g_val = _brute_force_gradients(policy, val, eng.featurizer.param_names)
    ref = (g_tr @ g_val.T).max(1)  # eq. 6
    np.testing.assert_allclose(scores, ref, atol=2e-5)
    lengths = [len(t) for t in train]
    ref_means = {t.trajectory_id: m.mean() for t, m in zip(train, np.split(ref, np.cumsum(lengths)[:-1]))}
    for r in ranking:
        assert r.score == pytest.approx(ref_means[r.trajectory_id], abs=2e-5)
    order = sorted(ref_means, key=lambda k: -ref_means[k])
    assert [r.trajectory_id for r in ranking][:5] == order[:5]
    assert [r.rank for r in ranking] == list(range(1, 11)) and sum(r.selected for r in ranking) == 5

    # averaged influence (eq. 4): the cosine with the gradient of the whole validation loss, the sum of
    # the raw per-pair gradients (it was the mean of the cosines with each normalised one)
    total = _brute_force_gradients(policy, val, eng.featurizer.param_names, raw=True).sum(0)
    np.testing.assert_allclose(eng.score_vectors(feats.vectors, "mean"), g_tr @ (total / np.linalg.norm(total)),
                               atol=2e-5)
    assert np.abs((g_tr @ g_val.T).mean(1) - g_tr @ (total / np.linalg.norm(total))).max() > 1e-3  # (they differ)
    eng.add_validation(neg, "negative")
    g_neg = _brute_force_gradients(policy, neg, eng.featurizer.param_names)
    w_pos, w_neg = 3 / 5, 2 / 5
    np.testing.assert_allclose(eng.score_vectors(feats.vectors), w_pos * ref - w_neg * (g_tr @ g_neg.T).max(1), atol=2e-5)


def test_projected_scores_track_exact_scores(setup):
    d, ckpt, train, val, _ = setup
    exact = Engine.create("transformer", ckpt, projector=ProjectorConfig(None))
    proj = Engine.create("transformer", ckpt, projector=ProjectorConfig(2048))
    for e in (exact, proj):
        e.add_validation(val)
    r_exact = {r.trajectory_id: r.score for r in exact.rank(train)[0]}
    r_proj = {r.trajectory_id: r.score for r in proj.rank(train)[0]}
    ids = sorted(r_exact)
    x, y = np.array([r_exact[i] for i in ids]), np.array([r_proj[i] for i in ids])
    # measured 0.99992 and 0.025 (k=2048); OPORP's error is ~sqrt(2/k) = 0.03 per inner product
    assert np.corrcoef(x, y)[0, 1] > 0.999 and np.abs(x - y).max() < 0.1, (np.corrcoef(x, y)[0, 1], np.abs(x - y).max())


def test_projected_mean_influence_is_eq6_and_survives_save_remove_and_old_indexes(setup, tmp_path):
    """Averaged influence with OPORP: the cosine with P(sum of the raw validation gradients), from the
    per-pair loop's gradients and the projector; the norms it needs are saved with the index, dropped
    with their trajectory, and an index without them (saved before them) refuses mean, not max."""
    import json

    from qoq.indexer.featurize import loop_gradients

    d, ckpt, train, val, neg = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(512))
    eng.add_validation(val)
    feat, policy = eng.featurizer, eng.featurizer.policy
    obs = torch.from_numpy(np.concatenate([windows(t.obs, policy.history) for t in val]))
    act = torch.from_numpy(np.concatenate([t.action for t in val]))
    raw = loop_gradients(policy, feat.param_names, obs, act)
    total = feat.projector.project({n: g.reshape(len(g), -1) for n, g in raw.items()}).double().sum(0).numpy()
    q = eng.featurize(train).vectors
    want = q.astype(np.float64) @ (total / np.linalg.norm(total))
    np.testing.assert_allclose(eng.score_vectors(q, "mean"), want, atol=1e-5)

    eng.add_validation(neg, "negative")
    both = eng.score_vectors(q, "mean")
    eng.save(tmp_path / "ix")
    again = Engine.load(tmp_path / "ix")
    np.testing.assert_array_equal(again.score_vectors(q, "mean"), both)
    for t in neg:
        again.index.remove(t.trajectory_id, "negative")
    np.testing.assert_allclose(again.score_vectors(q, "mean"), want, atol=1e-5)
    assert not again.index._sets["negative"].norms

    m = json.loads((tmp_path / "ix" / "index.json").read_text())
    for s in m["sets"].values():
        del s["norms"]
    (tmp_path / "ix" / "index.json").write_text(json.dumps(m))
    old = Engine.load(tmp_path / "ix")
    np.testing.assert_array_equal(old.score_vectors(q, "max"), eng.score_vectors(q, "max"))
    with pytest.raises(InvalidInput, match=r"mean influence needs the raw gradient norms .* 3 trajectories have "
                                           r"none \('val_0', 'val_1', 'val_2'\)"):
        old.score_vectors(q, "mean")


def test_good_demos_rank_above_bad_ones(setup):
    d, ckpt, train, val, _ = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(4096))
    eng.add_validation(val)
    ranking, _ = eng.rank(train)
    labels = {t.trajectory_id: t.success for t in train}
    assert sum(labels[r.trajectory_id] for r in ranking if r.selected) >= 4  # of 5 kept


def test_empty_index_and_save_load_roundtrip(setup, tmp_path):
    d, ckpt, train, val, _ = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(256))
    with pytest.raises(EmptyIndex):
        eng.rank(train)
    eng.add_validation(val)
    eng.save(tmp_path / "ix")
    again = Engine.load(tmp_path / "ix")
    assert again.config_hash == eng.config_hash
    a, _ = eng.rank(train)
    b, _ = again.rank(train)
    assert [(r.trajectory_id, r.score) for r in a] == [(r.trajectory_id, r.score) for r in b]


def test_add_validation_is_all_or_nothing(setup):
    d, ckpt, train, val, _ = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(256))
    eng.add_validation([val[1]])
    before = (eng.index.trajectories(), eng.index.size())
    with pytest.raises(InvalidInput, match="'val_1' is already in the positive validation set: nothing was added"):
        eng.add_validation([val[0], val[1]])
    with pytest.raises(InvalidInput, match="given twice"):
        eng.add_validation([val[2], val[2]])
    assert (eng.index.trajectories(), eng.index.size()) == before
    eng.add_validation([val[0], val[2]], which="negative")  # another set is another namespace
    assert eng.index.trajectories("negative") == [val[0].trajectory_id, val[2].trajectory_id]


def test_small_helpers():
    assert default_budget(4, [True, False, True, True]) == 3
    assert default_budget(5, [True, None, False, True, True]) == 2  # labels incomplete -> half
    assert (default_budget(0), default_budget(1), default_budget(2), default_budget(3)) == (0, 1, 1, 1)
    assert default_budget(6) == 3
    assert default_budget(3, [False, False, False]) == 1  # labelled all failed: at least one (it kept none)
    r = rank_trajectories([("b", 0.5, 3), ("a", 0.5, 2), ("c", 0.9, 1)], 2)
    assert [(x.trajectory_id, x.rank, x.selected) for x in r] == [("c", 1, True), ("a", 2, True), ("b", 3, False)]
    nan = float("nan")  # (unscored): last, by id, never selected -- sorted() put them anywhere
    r = rank_trajectories([("b", nan, 1), ("c", 0.1, 1), ("d", nan, 1), ("a", 0.9, 1)], 3)
    assert [(x.trajectory_id, x.selected) for x in r] == [("a", True), ("c", True), ("b", False), ("d", False)]
    means = trajectory_means(["x", "y"], [2, 3], np.array([1.0, 3.0, 0.0, 0.0, 3.0]))
    assert means == [("x", 2.0, 2), ("y", 1.0, 3)]
    assert select_pairs(np.array([0.1, 0.9, 0.5, 0.7]), 2).tolist() == [1, 3]


def test_history_windows_and_stream_agree():
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    w = windows(obs, 3)
    assert w.shape == (6, 3, 2)
    np.testing.assert_array_equal(w[0], obs[[0, 0, 0]])
    np.testing.assert_array_equal(w[4], obs[[2, 3, 4]])
    sw = StreamWindow(3)
    np.testing.assert_array_equal(np.stack([sw.push(o) for o in obs]), w)


def test_windows_of_a_cropped_trajectory_reach_back_into_its_context():
    obs = np.arange(16, dtype=np.float32).reshape(8, 2)
    for h in (1, 2, 3, 5):
        for start in (0, 1, 2, 6):
            np.testing.assert_array_equal(windows(obs[start:], h, obs[:start]), windows(obs, h)[start:])
    np.testing.assert_array_equal(windows(obs[3:], 3, obs[:0]), windows(obs[3:], 3))  # empty context: as none


def test_a_cropped_trajectory_featurizes_as_the_tail_of_the_whole(setup):
    """A validation demo cut out of a longer one (the grasp-and-move part) keeps the observations before
    the cut as context: its first pairs' gradients are those of the same pairs in the whole demo."""
    from qoq.indexer.trajectory import Trajectory

    _, ckpt, _, val, _ = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(64))
    t, start = val[0], 5
    whole = eng.featurize([t]).vectors[start:]
    cut = Trajectory(t.trajectory_id, t.obs[start:], t.action[start:], True, context=t.obs[:start])
    np.testing.assert_allclose(eng.featurize([cut]).vectors, whole, atol=1e-5)
    bare = Trajectory(t.trajectory_id, t.obs[start:], t.action[start:], True)  # without it: the first
    assert not np.allclose(eng.featurize([bare]).vectors[:2], whole[:2], atol=1e-3)  # windows repeat obs[start]
    with pytest.raises(InvalidInput, match="context"):
        Trajectory("x", t.obs, t.action, context=np.zeros((2, 3))).validate()


def test_a_zarr_store_keeps_cropped_trajectories_context(tmp_path):
    """write_zarr / read_zarr round-trip Trajectory.context (cut-out trajectories, e.g. the grasp-and-move
    validation demos), beside trajectories without one; a store without it reads as before."""
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.storage import read_archive, read_zarr, write_zarr
    from qoq.indexer.trajectory import Trajectory

    t = synthetic_trajectories(3, seed=6)
    trajs = [Trajectory("cut", t[0].obs[4:], t[0].action[4:], True, context=t[0].obs[:4]), t[1],
             Trajectory("cut2", t[2].obs[1:], t[2].action[1:], context=t[2].obs[:1])]
    write_zarr(tmp_path / "cut.zarr", trajs)
    # read_archive is what qoq index build / rank / train / import and the Ray re-ranker read through
    for got in (read_zarr(tmp_path / "cut.zarr"), read_archive(tmp_path / "cut.zarr"),
                read_archive(tmp_path / "cut.zarr", ["obs"])):
        assert got[1].context is None
        for g, w in zip(got, trajs):
            np.testing.assert_array_equal(g.obs, w.obs)
            if w.context is not None:
                np.testing.assert_array_equal(g.context, w.context)
    assert all(g.context is None for g in read_zarr(write_zarr(tmp_path / "plain.zarr", t)))
    import zarr

    zarr.open_group(str(tmp_path / "cut.zarr"), mode="a")["meta/context_ends"][-1] = 2  # does not fit
    with pytest.raises(InvalidInput, match="context"):
        read_zarr(tmp_path / "cut.zarr")


def test_ray_blocks_carry_a_cropped_trajectorys_context():
    """The Ray re-ranker's typed blocks (no pickle) keep Trajectory.context, so its first windows there
    are those of the single-process engine."""
    from qoq.indexer.ray_rank import _blocks, _decode
    from qoq.indexer.trajectory import Trajectory

    t = synthetic_trajectories(3, seed=5)
    trajs = [Trajectory("cut", t[0].obs[4:], t[0].action[4:], context=t[0].obs[:4]), t[1],
             Trajectory("cut2", t[2].obs[2:], t[2].action[2:], context=t[2].obs[:2])]
    got = []
    for blk in _blocks(trajs, 2):
        batch = {k: [v] for k, v in blk.items()}
        got += _decode(batch, 0)
    assert [g.trajectory_id for g in got] == ["cut", t[1].trajectory_id, "cut2"]
    assert got[1].context is None
    for g, w in zip(got, trajs):
        np.testing.assert_array_equal(g.obs, w.obs)
        if w.context is not None:
            np.testing.assert_array_equal(g.context, w.context)


def test_validation_index_remove_and_weights():
    ix = ValidationIndex(3, "h")
    v = np.eye(3, dtype=np.float32)
    ix.add(v[:2], "a")
    ix.add(v[2:], "b")
    q = np.array([[0, 0, 1]], np.float32)
    assert pair_scores(ix, q)[0] == pytest.approx(1.0)
    ix.remove("b")
    assert pair_scores(ix, q)[0] == pytest.approx(0.0)
    ix.add(v[2:], "neg", which="negative")
    assert pair_scores(ix, q)[0] == pytest.approx(0.5 * 0.0 - 0.5 * 1.0)


def test_index_load_recovers_from_a_crash_between_renames(tmp_path):
    ix = ValidationIndex(3, "h")
    ix.add(np.eye(3, dtype=np.float32), "a")
    ix.save(tmp_path / "ix")
    (tmp_path / "ix").rename(tmp_path / ".ix.old")  # what a crash after the first os.replace leaves
    back = ValidationIndex.load(tmp_path / "ix")
    assert back.size() == 3 and (tmp_path / "ix").exists()


def test_live_update_after_add_is_chunk_independent():
    from qoq.indexer.live import update_after_add

    rng = np.random.default_rng(0)
    stored, new = rng.normal(size=(50, 8)).astype(np.float32), rng.normal(size=(7, 8)).astype(np.float32)
    pos0, neg0 = np.full(50, -1.0), np.full(50, -1.0)
    whole = update_after_add(pos0, neg0, stored, new, "positive")
    chunked = update_after_add(pos0, neg0, stored, new, "positive", rows_per_product=3)
    np.testing.assert_array_equal(whole[0], chunked[0])
    np.testing.assert_allclose(whole[0], np.maximum(-1.0, (stored @ new.T).max(1)), rtol=1e-6)
    assert (whole[1] == -1.0).all()
    # from the real maxes of an earlier set (a floor of -1 let a mutant that overwrote the max pass):
    # the result is the max over both sets, and rows whose old max is larger keep it
    old = rng.normal(size=(5, 8)).astype(np.float32)
    pos1, neg1 = (stored @ old.T).max(1).astype(np.float64), np.full(50, -np.inf)
    for rows in (None, 3):
        pos2, neg2 = update_after_add(pos1, neg1, stored, new, "positive", rows_per_product=rows)
        np.testing.assert_allclose(pos2, (stored @ np.vstack([old, new]).T).max(1), rtol=1e-6)
        assert (neg2 == -np.inf).all()
        _, neg3 = update_after_add(pos1, neg1, stored, new, "negative", rows_per_product=rows)
        np.testing.assert_allclose(neg3, (stored @ new.T).max(1), rtol=1e-6)
    assert ((stored @ old.T).max(1) > (stored @ new.T).max(1)).any()  # (the case the floor hid)


def test_zero_validation_gradients_are_refused_and_a_non_finite_trajectory_is_named(tmp_path, caplog):
    """An all-zero observation has no gradient w.r.t. the first layer's weight: as a validation vector
    it put a floor of 0 under every pair's max. And one trajectory whose gradients overflow failed a
    whole ranking with 'vectors contain NaN/Inf', naming none."""
    from qoq.indexer.trajectory import Trajectory

    train = synthetic_trajectories(4, seed=1)
    policy = build("mlp", obs_dim=5, action_dim=2, hidden=16)
    ckpt = save_checkpoint(policy, tmp_path / "p.pt")
    eng = Engine.create("mlp", ckpt, ["encoder.weight"], ProjectorConfig(64))  # (untrained: obs_norm is identity)
    good = synthetic_trajectories(1, good=True, seed=2, prefix="val")[0]
    obs = good.obs.copy()
    obs[:3] = 0.0
    idle = Trajectory("idle", obs, good.action, True)
    with pytest.raises(InvalidInput, match="'idle': 3 of its 24 pairs have a zero gradient"):
        eng.add_validation([good, idle])
    assert eng.index.size() == 0  # all or nothing
    with pytest.raises(InvalidInput, match="zero gradient"):
        eng.index.add(np.zeros((2, eng.featurizer.dim), np.float32), "z")
    eng.add_validation([good])
    # as training pairs they score 0 whatever they hold: ranked, with a warning that names them
    import logging

    with caplog.at_level(logging.WARNING, logger="qoq.indexer.engine"):
        _, scores = eng.rank(train + [idle])
    assert np.all(scores[-len(idle):][:3] == 0.0)
    assert "3 pairs of 1 trajectories have a zero gradient" in caplog.text and "idle (3)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="qoq.indexer.engine"):
        eng.rank(train)
    assert "zero gradient" not in caplog.text
    huge = Trajectory("huge", np.full((6, 5), 3e38, np.float32), np.ones((6, 2), np.float32))
    with pytest.raises(InvalidInput, match=r"gradients of \['huge'\] are not finite"):
        eng.rank(train + [huge])


@pytest.mark.parametrize("edit, where", [
    (lambda m: m.pop("sets"), "index.json: corrupt manifest (KeyError"),
    (lambda m: m["sets"]["positive"]["rows"].__setitem__(0, [99, "a", 0]), "positive.faiss: its vector ids"),
    (lambda m: m["sets"]["positive"]["rows"].append([7, "ghost", 0]), "positive.faiss: its vector ids"),
    (lambda m: m["sets"]["positive"]["rows"].pop(), "positive.faiss: its vector ids"),
    (lambda m: m.__setitem__("next_id", 0), "positive.faiss: its vector ids"),  # later adds would reuse ids
    (lambda m: m.__setitem__("dim", "four"), "corrupt manifest"),
    (lambda m: m["sets"]["positive"].__setitem__("norms", [[99, 1.0]]), "gradient norms do not match its rows"),
    (lambda m: m["sets"]["positive"].__setitem__("norms", [[0, -1.0]]), "gradient norms do not match its rows"),
])
def test_an_index_whose_manifest_disagrees_with_its_vectors_is_corrupt(tmp_path, edit, where):
    """Such an index loaded and failed later (IndexError at vectors()), or scored a vector whose
    trajectory no longer counted in the set weights."""
    import json

    from qoq.indexer.errors import CorruptArtefact

    ix = ValidationIndex(4, "h")
    v = np.eye(4, dtype=np.float32)
    ix.add(v[:2], "a")
    ix.add(v[2:], "b")
    ix.save(tmp_path / "ix")
    assert ValidationIndex.load(tmp_path / "ix").size() == 4
    m = json.loads((tmp_path / "ix" / "index.json").read_text())
    edit(m)
    (tmp_path / "ix" / "index.json").write_text(json.dumps(m))
    with pytest.raises(CorruptArtefact, match=where.replace("(", r"\(")):
        ValidationIndex.load(tmp_path / "ix")


def test_mean_influence_direction_follows_adds_and_removes():
    """mean_ip keeps its total gradient per state of the set: an add or removal must renew it."""
    rng = np.random.default_rng(3)

    def unit(n):
        v = rng.normal(size=(n, 6)).astype(np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True), rng.uniform(0.1, 5.0, n)

    (a, na), (b, nb), q = unit(4), unit(3), unit(5)[0]
    ix = ValidationIndex(6, "h")
    ix.add(a, "a", norms=na)
    first = ix.mean_ip(q)
    ix.add(b, "b", norms=nb)
    fresh = ValidationIndex(6, "h")
    fresh.add(a, "a", norms=na)
    fresh.add(b, "b", norms=nb)
    total = (na[:, None] * a).sum(0) + (nb[:, None] * b).sum(0)
    np.testing.assert_allclose(ix.mean_ip(q), q @ (total / np.linalg.norm(total)), atol=1e-6)
    np.testing.assert_array_equal(ix.mean_ip(q), fresh.mean_ip(q))
    ix.remove("b")
    np.testing.assert_array_equal(ix.mean_ip(q), first)


def test_split_by_trajectory_cuts_and_checks_the_count():
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.scoring import split_by_trajectory

    parts = split_by_trajectory(np.arange(6.0), [1, 3, 2])
    assert [p.tolist() for p in parts] == [[0.0], [1.0, 2.0, 3.0], [4.0, 5.0]]
    assert split_by_trajectory(np.zeros(0), []) == []
    with pytest.raises(InvalidInput, match="5 per-pair values for 6 pairs"):
        split_by_trajectory(np.zeros(5), [3, 3])


def test_the_scoring_progress_bar_moves_per_featurizer_batch(setup, monkeypatch):
    """It moved once per chunk, and a chunk is ~512 MB of vectors: with a small k the whole archive (60,000
    pairs, 40 s) showed 0 % until it was done."""
    import tqdm

    d, ckpt, train, val, neg = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(64), batch_size=32)
    eng.add_validation(val)
    updates: list[int] = []

    class Bar:
        def __init__(self, *a, **kw):
            pass

        def update(self, n):
            updates.append(n)

        def close(self):
            pass

    monkeypatch.setattr(tqdm, "tqdm", Bar)
    n = sum(len(t) for t in train)
    eng.score(train, progress=True)  # one chunk (k = 64)
    assert sum(updates) == n and len(updates) == -(-n // 32)


def test_score_chunks_cut_by_trajectories_score_against_the_given_index_and_hold_the_lock(setup):
    """Engine.score_chunks is the one chunk loop of Engine.score and the server's RerankArchive: chunks of
    whole trajectories, progress in trajectories, the index it is given (a copy), the featurizer lock
    held while each chunk is featurized."""
    import threading

    d, ckpt, train, val, neg = setup
    eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(512))
    eng.add_validation(val)
    other = eng.index.copy()
    eng.add_validation(neg, "negative")  # (self.index now differs from the copy)
    lock, held = threading.Lock(), []
    real = eng.featurize
    eng.featurize = lambda chunk, **kw: (held.append((lock.locked(), len(chunk))), real(chunk, **kw))[1]
    parts = list(eng.score_chunks(train, chunk_trajectories=3, index=other, featurize_lock=lock))
    eng.featurize = real
    assert [n for n, _ in parts] == [3, 6, 9, 10] and held == [(True, 3), (True, 3), (True, 3), (True, 1)]
    got = np.concatenate([p["max"] for _, p in parts])
    np.testing.assert_allclose(got, pair_scores(other, eng.featurize(train).vectors), rtol=0, atol=1e-6)
    np.testing.assert_allclose(eng.score(train)["max"], pair_scores(eng.index, eng.featurize(train).vectors),
                               rtol=0, atol=1e-6)
    assert not np.allclose(got, eng.score(train)["max"])


def test_rank_of_one_trajectory_agrees_with_the_whole_ranking():
    """FinishTrajectory and GetTrajectory sorted every stored trajectory for one entry (0.8 s a call at 100k
    trajectories, finishes back to back stalled a station to ~40 pairs/s: a review); rank_of counts instead."""
    from qoq.indexer.scoring import rank_of, rank_trajectories

    rng = np.random.default_rng(0)
    for n, budget in ((1, 0), (7, 3), (200, 50), (200, 500)):
        scores = rng.choice([0.1, 0.2, 0.3, float("nan"), -0.0, 0.0], n) if n > 7 else rng.normal(size=n)
        means = [(f"t{rng.integers(1000)}_{i}", float(s), int(rng.integers(1, 9))) for i, s in enumerate(scores)]
        rng.shuffle(means)
        whole = {r.trajectory_id: r for r in rank_trajectories(means, min(budget, n))}
        for tid, _, _ in means:
            one = rank_of(means, tid, budget)
            ref = whole[tid]
            assert (one.rank, one.selected, one.n_pairs) == (ref.rank, ref.selected, ref.n_pairs), tid
            assert one.score == ref.score or (one.score != one.score and ref.score != ref.score)
    assert rank_of(means, "nope", 1) is None


def test_a_stream_window_seeded_with_a_context_agrees_with_windows():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(6, 3)).astype(np.float32)
    for h in (1, 2, 3, 4):
        for n_ctx in (0, 1, 2, 3, 5):  # (shorter than h - 1: its first row repeats, as windows() clamps)
            ctx = rng.normal(size=(n_ctx, 3)).astype(np.float32)
            sw = StreamWindow(h, ctx)
            np.testing.assert_array_equal(np.stack([sw.push(o) for o in obs]), windows(obs, h, ctx), err_msg=f"{h} {n_ctx}")


def test_library_misuses_are_named(setup, caplog):
    """A library walkthrough: a k over the gradient size was taken without a word (a 25x larger index than
    qoq index build's), a __main__ factory gave an index only that script could load, a typo'd aggregate was
    refused after the first chunk was featurized, ragged lists and a pair tuple in the wrong order were
    numpy's and protobuf's tracebacks."""
    import logging

    from qoq.client.messages import score_pairs_request
    from qoq.indexer.trajectory import Trajectory

    _, ckpt, train, val, _ = setup
    with caplog.at_level(logging.WARNING, logger="qoq.indexer.engine"):
        eng = Engine.create("transformer", ckpt, projector=ProjectorConfig(None))
        d = eng.featurizer.n_params
        Engine.create("transformer", ckpt, projector=ProjectorConfig(d + 1))
    assert f"proj_dim {d + 1} exceeds the {d} gradient parameters" in caplog.text
    assert caplog.text.count("exceeds") == 1  # (not for the exact one)
    import sys

    main = sys.modules["__main__"]
    main_load = getattr(main, "load", None)
    main.load = lambda path: build("mlp", obs_dim=5, action_dim=2)  # (a notebook's factory)
    try:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="qoq.indexer.engine"):
            Engine.create("__main__:load", ckpt, projector=ProjectorConfig(None))
        assert "lives in this script or notebook (__main__)" in caplog.text
    finally:
        if main_load is None:
            del main.load
        else:
            main.load = main_load
    eng.add_validation(val)
    calls = []
    feat = eng.featurize
    eng.featurize = lambda *a, **kw: calls.append(1) or feat(*a, **kw)
    with pytest.raises(InvalidInput, match="aggregate must be 'max' or 'mean', got 'maxx'"):
        eng.rank(train, aggregate="maxx")
    assert calls == []
    with pytest.raises(InvalidInput, match="trajectory 'r': obs is not an array of numbers"):
        Trajectory("r", [[1, 2, 3, 4, 5], [1, 2]], [[0, 0], [0, 0]])
    with pytest.raises(ValueError, match=r"pair 0: want \(trajectory_id: str, step: int, obs, action\)"):
        score_pairs_request([(0, "id", [0.0] * 5, [0.0] * 2)])
