"""The benchmark's set-up and tables (the full run is `hd2reg benchmark`, a script that prints numbers)."""

import json

import pytest

import hd2reg_ros.model.checkpoint as checkpoint_module
from hd2reg_ros.eval.benchmark import OURS, OURS_REFINED, Benchmark, BenchmarkTables, render


def test_both_hd2reg_variants_share_one_loaded_model(tmp_path, monkeypatch):
    loads = []
    load = checkpoint_module.load_checkpoint
    monkeypatch.setattr(checkpoint_module, "load_checkpoint", lambda *a, **k: loads.append(a) or load(*a, **k))
    bench = Benchmark(tmp_path, None, frames=5, max_pairs=1, progress=False)
    plain, refined = bench.registrars[OURS], bench.registrars[OURS_REFINED]
    assert len(loads) == 1 and plain.model is refined.model
    assert plain.config.hd2reg.refine == "none" and refined.config.hd2reg.refine == "gicp"


def test_real_data_is_an_argument_not_a_path_beside_the_clone(tmp_path):
    bench = Benchmark(tmp_path, None, frames=5, max_pairs=1, progress=False)
    bench.real()  # no folder given: no real cases, nothing read from outside the repository
    assert bench.tables.real_rows == []
    missing = Benchmark(tmp_path, None, frames=5, max_pairs=1, progress=False, real_data=tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match="absent"):
        missing.real()


def test_tables_round_trip_through_json_and_render(tmp_path):
    row = {"sequence": "seed 1", "step": 1, "method": OURS, "drift_t_pct": 0.5, "drift_r_deg_per_100m": 1.0,
           "drift_lengths_m": [10, 80], "ate_m": 0.1, "mean_ms": 700.0, "status": "ok 9"}
    pair = {"sequence": "seed 1", "method": OURS, "pairs": 3, "rr": 1.0, "rre_deg_mean": 0.3, "rte_m_mean": 0.06,
            "rre_deg_median": 0.2, "rte_m_median": 0.05, "mean_ms": 900.0, "failures_reported": 0}
    tables = BenchmarkTables([row], [pair], [], pair_frames=50)
    tables.to_json(tmp_path / "benchmark.json")
    assert json.loads((tmp_path / "benchmark.json").read_text())["pair_frames"] == 50
    out = render(tmp_path / "benchmark.json", tmp_path / "B.md", "hd2reg benchmark --test")
    text = out.read_text()
    assert text == tables.markdown("hd2reg benchmark --test") + "\n"
    assert "| seed 1 | 1 | HD2Reg (paper: SVD) | 0.50 |" in text and "(50 frames each)" in text
