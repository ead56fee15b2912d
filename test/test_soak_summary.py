"""scripts/soak_node.py's verdict: equal windows at both ends; a leak fails it, a stationary swing does not."""

import importlib.util
from pathlib import Path

import numpy as np

spec = importlib.util.spec_from_file_location("soak_node", Path(__file__).parents[1] / "scripts" / "soak_node.py")
soak = importlib.util.module_from_spec(spec)
spec.loader.exec_module(soak)


def series(rss):
    return [{"t_s": 5.0 * i, "answered": 10 * i, "rss_mb": float(v)} for i, v in enumerate(rss)]


def test_stationary_swings_pass_and_a_leak_fails():
    rng = np.random.default_rng(0)
    swing = 600 + rng.uniform(-10, 10, 400)  # resting ~600 MB ...
    swing[::6] = 900 + rng.uniform(-20, 20, len(swing[::6]))  # ... in-frame peaks ~900 MB
    swing[250] = 1050  # one high sample late in the run: a maximum over the run, not a trend
    s = soak.summarise(series(swing), warmup_clouds=300)
    assert s["within_10pct"] and s["max_change_pct"] > 10
    leak = swing + np.linspace(0, 200, 400)  # +0.5 MB per sample
    s = soak.summarise(series(leak), warmup_clouds=300)
    assert not s["within_10pct"] and s["slope_mb_per_100_clouds"] > 3
