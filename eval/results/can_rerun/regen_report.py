"""Re-render results.md + plots of a paper run whose report step failed (the run's results.json is whole):
recompute seed 0's QoQ pair scores from its all-data checkpoint, check they give the recorded curation
accuracies, then write_report as the run would have."""
import json, sys
from pathlib import Path

from qoq.eval.curation import by_trajectory
from qoq.eval.experiment import PaperConfig, Runner
from qoq.eval.report import write_report

out = Path(sys.argv[1])
res = json.loads((out / "results.json").read_text())
cfg = PaperConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in res["config"].items()
                     if k in PaperConfig.__dataclass_fields__})
r = Runner(cfg, out, progress=False)
try:
    assert cfg.training_id() == res["training_id"], (cfg.training_id(), res["training_id"])
    train, val_full, val_gm, _ = r.data()
    labels = {t.trajectory_id: bool(t.success) for t in train}
    eng = r.engine(out / "checkpoints" / "all_data_seed0.pt", val_gm)
    s = eng.score(train, ("max", "mean"))
    for key, m in (("max", "qoq"), ("mean", "mean_influence")):
        acc = by_trajectory(m, train, s[key], res["budget"])[0].accuracy(labels)
        want = res["per_seed"][0]["curation_accuracy"][m]
        print(m, acc, want)
        assert abs(acc - want) < 1e-12
    write_report(out, res, train, {"pair_scores": s["max"]})
finally:
    r.close()
print("wrote", out / "results.md")
