"""The benchmark's set-up and tables (the full run is `hd2reg benchmark`, a script that prints numbers)."""

import json

import pytest

import hd2reg_ros.model.checkpoint as checkpoint_module
from hd2reg_ros.eval.benchmark import OURS, OURS_REFINED, Benchmark, BenchmarkTables, acceptance_section, render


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
    row = {"sequence": "seed 1", "feed": "every 5th", "method": OURS, "strategy": "tracked", "drift_t_pct": 0.5,
           "drift_r_deg_per_100m": 1.0, "drift_lengths_m": [10, 80], "ate_m": 0.1, "mean_ms": 70.0, "p95_ms": 90.0,
           "bad_steps": 0, "bad_steps_any": 1, "registrar_calls": 3, "status": "ok/track 9"}
    peer = {**row, "method": "KISS-ICP", "strategy": "", "registrar_calls": None, "status": ""}
    pair = {"sequence": "seed 1", "method": OURS, "pairs": 3, "rr": 1.0, "rre_deg_mean": 0.3, "rte_m_mean": 0.06,
            "rre_deg_median": 0.2, "rte_m_median": 0.05, "mean_ms": 900.0, "failures_reported": 0}
    tables = BenchmarkTables([row, peer], [pair], [], pair_frames=50)
    tables.to_json(tmp_path / "benchmark.json")
    assert json.loads((tmp_path / "benchmark.json").read_text())["pair_frames"] == 50
    out = render(tmp_path / "benchmark.json", tmp_path / "B.md", "hd2reg benchmark --test")
    text = out.read_text()
    assert text == tables.markdown("hd2reg benchmark --test") + "\n"
    assert "| seed 1 | every 5th | HD2Reg (paper: SVD) | tracked | 0.50 |" in text and "(50 frames each)" in text
    assert "| 70 | 90 | 0 | 1 | 3 | ok/track 9 |" in text
    assert "| seed 1 | every 5th | KISS-ICP | - | 0.50 |" in text and "| 70 | 90 | 0 | 1 | - |  |" in text


def test_the_acceptance_table_is_embedded_when_docs_have_it(tmp_path):
    (tmp_path / "ACCEPTANCE.md").write_text("# A\n\n## Thresholds\n\nx\n\n## False accepts / false rejects\n\n"
                                            "| backend | FA |\n| --- | --- |\n| hd2reg | 0 / 9 |\n\n## Closest calls\n\ny\n")
    assert acceptance_section(tmp_path) == "| backend | FA |\n| --- | --- |\n| hd2reg | 0 / 9 |"
    tables = BenchmarkTables([], [], [], pair_frames=50)
    tables.to_json(tmp_path / "benchmark.json")
    text = render(tmp_path / "benchmark.json", tmp_path / "B.md", "hd2reg benchmark").read_text()
    assert "## Acceptance: false accepts / false rejects" in text and "| hd2reg | 0 / 9 |" in text
    assert "Closest calls" not in text
    assert acceptance_section(tmp_path / "absent") == ""


def test_hd2reg_only_leaves_the_peers_out(tmp_path):
    full = Benchmark(tmp_path, None, frames=5, max_pairs=1, progress=False)
    assert {n for n, _ in full.odometry_methods} > {OURS, OURS_REFINED}
    assert "small_gicp (from identity)" in full.pair_functions()
    judged = Benchmark(tmp_path, None, frames=5, max_pairs=1, progress=False, hd2reg_only=True)
    assert {n for n, _ in judged.odometry_methods} == {OURS, OURS_REFINED}
    assert set(judged.pair_functions()) == {OURS, OURS_REFINED}
