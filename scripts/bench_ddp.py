#!/usr/bin/env python3
"""Training throughput with 1 vs W data-parallel processes (the same ``hd2reg train`` command and YAML).

For each process count the recipe runs for ``--pairs`` training pairs: plain ``hd2reg train`` for 1 and
``torchrun --standalone --nproc-per-node W -m hd2reg_ros.cli train`` for more. The pair order is the same for
every W (see hd2reg_ros/train/distributed.py), so the script also prints the mean training loss over the same
pairs in windows: the per-pair-seen comparison of the runs' loss curves.

Throughput is the steady state read from ``train_log.jsonl``: pairs / seconds over the optimiser steps after the
first ``--warmup`` pairs (a step's ``sec`` runs from the end of the previous step, so waiting for data counts);
wall time includes start-up (imports, neighbour calibration, kernel points) and the closing validation.

    .venv/bin/python scripts/bench_ddp.py --config config/train_lidar.yaml --pairs 24 --nproc 1 2
    .venv/bin/python scripts/bench_ddp.py --config config/train_lidar.yaml --pairs 64 --nproc 2 --device cuda
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from hd2reg_ros.config import load_train_config

REPO = Path(__file__).resolve().parents[1]


def parse_value(text: str):
    """``--set`` values are YAML scalars or lists (``0.98``, ``true``, ``[1, 2]``)."""
    return yaml.safe_load(text)


def derived_recipe(config: Path, pairs: int, overrides: list[str]) -> dict:
    """The recipe for ``pairs`` pairs in one epoch (no validation until the end), one validation pair."""
    with open(config, encoding="utf-8") as f:
        recipe = yaml.safe_load(f) or {}
    recipe.setdefault("data", {})["val_pairs"] = 1
    recipe.setdefault("optim", {}).update(max_steps=pairs, epoch_steps=pairs, checkpoint_every=pairs)
    for item in overrides:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        if not name:
            raise SystemExit(f"--set {item}: expected SECTION.KEY=VALUE")
        recipe.setdefault(section, {})[name] = parse_value(value)
    return recipe


def run(recipe_path: Path, out: Path, nproc: int, device: str, threads: int | None) -> float:
    """One training run; returns its wall time in seconds."""
    train = ["-m", "hd2reg_ros.cli", "train", "--config", str(recipe_path), "--out", str(out), "--device", device,
             "--quiet"]
    cmd = [sys.executable, *train] if nproc == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc), *train]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    if threads:  # else torch's default for one process, and torchrun's OMP_NUM_THREADS=1 for several
        env["OMP_NUM_THREADS"] = str(threads)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return wall


def steps_of(out: Path) -> list[dict]:
    lines = [json.loads(s) for s in (out / "train_log.jsonl").read_text().splitlines()]
    return [d for d in lines if "total" in d]


def per_pair_losses(steps: list[dict]) -> np.ndarray:
    """Each optimiser step's mean loss, repeated for each of its pairs (index = pair seen - 1)."""
    return np.concatenate([np.full(d.get("pairs", 1), d["total"]) for d in steps])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=REPO / "config" / "train_lidar.yaml")
    parser.add_argument("--pairs", type=int, default=24, help="training pairs per run")
    parser.add_argument("--nproc", type=int, nargs="+", default=[1, 2], help="process counts to time")
    parser.add_argument("--warmup", type=int, default=4, help="leading pairs left out of the steady state")
    parser.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=None,
                        help="OMP_NUM_THREADS of every training process (default: torch's for 1 process, 1 per "
                             "process under torchrun)")
    parser.add_argument("--window", type=int, default=0, help="pairs per loss window (default: pairs / 4)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a recipe key, e.g. --set data.num_workers=4 (repeatable)")
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary folder)")
    args = parser.parse_args()
    if args.pairs <= args.warmup:
        raise SystemExit("--pairs must exceed --warmup")

    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        recipe_path = root / "recipe.yaml"
        recipe_path.write_text(yaml.safe_dump(derived_recipe(args.config, args.pairs, args.overrides)),
                               encoding="utf-8")
        load_train_config(recipe_path)  # a typo in --set fails here, not in every process
        print(f"recipe: {args.config} for {args.pairs} pairs ({' '.join(args.overrides) or 'no overrides'}), "
              f"device {args.device}, {os.cpu_count()} CPUs, OMP_NUM_THREADS {args.threads or 'default'}, "
              f"load average {os.getloadavg()[0]:.1f}")
        rows, curves = [], []
        for k, nproc in enumerate(args.nproc):
            out = root / f"run{k}_nproc{nproc}"
            wall = run(recipe_path, out, nproc, args.device, args.threads)
            steps = steps_of(out)
            seen = np.cumsum([d.get("pairs", 1) for d in steps])
            steady = [d for d, n in zip(steps, seen) if n - d.get("pairs", 1) >= args.warmup]
            pairs_s = sum(d.get("pairs", 1) for d in steady) / sum(d["sec"] for d in steady)
            rows.append((nproc, wall, pairs_s))
            curves.append(per_pair_losses(steps))
            print(f"  {nproc} process(es): {pairs_s:.3f} pairs/s steady, wall {wall:.1f} s "
                  f"(load average {os.getloadavg()[0]:.1f} after)", flush=True)

        base = rows[0][2]
        print("\nprocesses  pairs/s (steady)  speed-up  wall [s]")
        for nproc, wall, pairs_s in rows:
            print(f"{nproc:9d}  {pairs_s:16.3f}  {pairs_s / base:7.2f}x  {wall:8.1f}")

        window = args.window or max(1, args.pairs // 4)
        n = min(len(c) for c in curves)
        print(f"\nmean training loss per pair seen, windows of {window} pairs (same pairs in every run):")
        print("pairs      " + "  ".join(f"{p:>9d}p" for p in args.nproc))
        for lo in range(0, n, window):
            hi = min(lo + window, n)
            print(f"{lo + 1:4d}-{hi:<4d}  " + "  ".join(f"{c[lo:hi].mean():10.4f}" for c in curves))
        print("all        " + "  ".join(f"{c[:n].mean():10.4f}" for c in curves))


if __name__ == "__main__":
    main()
