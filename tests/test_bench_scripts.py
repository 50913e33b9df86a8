"""Each benchmark script runs end to end at toy size and writes strict JSON (NaN as null) with the
fields its docstring and the README name; a results folder that does not exist yet is made first."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from repo_scripts import ROOT

RUNS = {
    "featurize": (["--pairs", "8", "--naive-pairs", "2", "--k", "64", "--batch", "4", "--repeats", "1"],
                  ["qoq_pairs_per_s", "naive_pairs_per_s", "speedup", "max_abs_diff_vs_naive", "mlp", "machine"]),
    "flat_search": (["--batches", "1", "3", "--reps", "1"], ["machine", "results"]),
    "index_types": (["--sizes", "500", "--queries", "20", "--dim", "16", "--clusters", "5"], ["args", "rows"]),
    "stall_probe": (["--seconds", "0.3"], ["stalls", "max_stall_ms"]),
    "read_archives": (["--demos", "20", "--rounds", "1"], ["seconds_median", "demos", "base_reads_the_same"]),
    "oporp_scatter": (["--quick"], ["machine", "shapes"]),
    "store_ops": (["--trajectories", "300", "--repeats", "1", "--finishes", "1"], ["args", "rows"]),
    "compact": (["--trajectories", "60", "--steps", "5", "--k", "64"], ["args", "rows"]),
    "vectors_mode": (["--pairs", "300", "600", "--k", "256", "--repeats", "1"], ["args", "sizes", "summary"]),
}


def _strict(text: str) -> object:
    def no_nan(c: str):
        raise AssertionError(f"{c} in the results file: not strict JSON")
    return json.loads(text, parse_constant=no_nan)


@pytest.mark.parametrize("name", sorted(RUNS))
def test_benchmark_script_runs_and_writes_strict_json(name, tmp_path):
    args, fields = RUNS[name]
    out = tmp_path / "not_yet" / f"{name}.json"  # (the folder was not made: a FileNotFoundError at the end)
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), *args, "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    res = _strict(out.read_text())
    assert all(f in res for f in fields), sorted(res)
    # which code and command measured it (no file said; found by a review of the benchmarks)
    prov, head = res["provenance"], subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    assert prov["command"][0] == f"{name}.py" and "--out" in prov["command"] and "torch" in prov["versions"]
    assert prov["commit"] == (head.stdout.strip() if head.returncode == 0 else None)
    assert isinstance(prov["uncommitted_changes"], bool) or prov["commit"] is None
    if name == "featurize":
        assert "None" not in res["command"]  # (--threads None, which argparse refuses, when left out)
    if name == "featurize":
        assert res["max_abs_diff_vs_naive"] < 1e-5 and res["qoq_pairs_per_s"] > 0  # (naive pairs < 8 crashed)
    if name == "index_types":
        assert {row["index"].split()[0] for row in res["rows"]} == {"flat", "ivf", "hnsw"}
        assert all(row["qps"] > 0 and 0 <= row["recall"] <= 1 for row in res["rows"])
    if name == "oporp_scatter":  # every layout computes OPORP's sketch
        rows = [row for shape in res["shapes"].values() for row in shape.values()]
        assert len(rows) == 8 and all(v < 1e-4 for row in rows for v in row["max_abs_diff_vs_index_add_dim1"].values())
    if name == "store_ops":  # (the store, built in a temp folder, is gone)
        row = res["rows"][0]
        assert row["trajectories"] == 300 and row["pairs"] == 1200 and row["finish_trajectory"]["wall_ms"] > 0
    if name == "compact":  # 30 % of 60 trajectories' rows dropped
        row = res["rows"][0]
        assert (row["pairs"], row["discarded_trajectories"], row["pairs_after"]) == (300, 18, 210) and row["compact_s"] > 0
    if name == "vectors_mode":  # both modes ran, on the same pairs, to the same maxes
        assert [z["pairs"] for z in res["sizes"]] == [300, 600] and res["summary"]["max_abs_diff_of_maxes"] < 1e-6
        assert all(z["rows"][m]["add_validation_s"] > 0 for z in res["sizes"] for m in ("memory", "disk"))
        assert set(res["summary"]["rss_bytes_per_added_pair"]) == {"memory", "disk"}
    if name == "read_archives":
        assert set(res["seconds_median"]) == {f"{r} {k}" for r in ("station", "indexer") for k in ("all keys", "two keys")}
        assert not list(tmp_path.glob("*.hdf5"))  # (the generated archive is removed)


def test_benchmark_scripts_answer_help_and_refuse_a_folder_as_results_path_at_once(tmp_path):
    for name in ("featurize", "stall_probe", "echo_server"):
        r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), "--help"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage:" in r.stdout  # (echo_server started serving on --help)
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "stall_probe.py"), "--seconds", "30",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=20)
    assert r.returncode != 0 and "is a folder" in r.stderr


def test_serve_benchmark_refuses_cpu_sets_that_overlap_at_once(tmp_path):
    """--server-cpus 0,1 --station-cpus 1 was taken: the 'pinned apart' run shared a core (a review)."""
    import os

    cpus = sorted(os.sched_getaffinity(0))[-2:]  # (ones this process may use: a CI job may offer only one)
    c = cpus[-1]
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "serve.py"), "--out", str(tmp_path / "s.json"),
                        "--server-cpus", ",".join(map(str, cpus)), "--station-cpus", f"{c}"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and f"share CPUs [{c}]: pin them apart" in r.stderr, r.stderr
    assert not (tmp_path / "s.json").exists()
