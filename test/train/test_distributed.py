"""Data-parallel training: ``torchrun --nproc-per-node 2 -m hd2reg_ros.cli train`` on CPU (gloo) against the
single-process trainer.

The tiny recipe below makes the loss a deterministic function of (weights, pair): ``loss.max_points`` exceeds
every pair's correspondence count, so no correspondences are sampled. Two processes and one then differ only in
how the weights move, which is what the checks compare:

- one optimiser step of the 2-process run equals ``p0 - lr * (g_a + g_b)`` computed here from the two pairs'
  gradients at the same weights (gradient averaging, lr x W, the pairs each rank got);
- the whole run ends bit-identical to one process that sums the same pairs' gradients two at a time and steps at
  twice the per-pair rate (without that scaling it does not);
- only rank 0 writes (checkpoints load with weights_only=True), and an interrupted 2-process run resumed
  ends bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hd2reg_ros.config import TrainConfig
from hd2reg_ros.train import distributed as ddp
from hd2reg_ros.model.checkpoint import load_checkpoint
from hd2reg_ros.train.trainer import EpochSampler, Trainer, detector_weight

REPO = Path(__file__).resolve().parents[2]
RECIPE = {
    "model": {"first_feats_dim": 8, "gnn_feats_dim": 16, "norm": "instance"},
    # 512 > the <= 290 correspondences of these pairs: no sampling (no RNG in the loss).
    "loss": {"max_points": 512, "warmup_epochs": 1},
    "data": {"train_seeds": [1, 2], "val_seeds": [3], "sensors": ["vlp16"], "styles": ["road"],
             "pairs_per_world": 2, "max_points": 1500, "min_correspondences": 32, "val_pairs": 1,
             "num_workers": 0},
    # 5 pairs per epoch: with 2 ranks each epoch ends on a short group (one real pair, one padding pair).
    # Plain SGD (momentum 0): there gradient averaging with lr x W is per-pair SGD to first order; momentum
    # adds a transient of ~1/(1 - momentum) optimiser steps (docs/TRAINING.md; scripts/bench_ddp.py --curve).
    # One thread: bit-reproducible CPU backward (see test_trainer_resume.py).
    "optim": {"epoch_steps": 5, "max_steps": 10, "checkpoint_every": 4, "lr": 0.03, "momentum": 0.0,
              "threads": 1},
}
TOTAL = RECIPE["optim"]["max_steps"]


def recipe(**optim) -> TrainConfig:
    data = json.loads(json.dumps(RECIPE))
    data["optim"].update(optim)
    return TrainConfig.model_validate(data)


def torchrun(config_path: Path, out: Path, *extra: str) -> str:
    """``hd2reg train`` in 2 gloo processes; returns stdout (rank 0's report)."""
    # --standalone: a local rendezvous on a free port (no fixed port to collide with a parallel run).
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "hd2reg_ros.cli", "train", "--config", str(config_path), "--out", str(out), "--device", "cpu",
           "--quiet", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"torchrun failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr[-4000:]}"
    return proc.stdout


def train_losses(run: Path) -> list[dict]:
    lines = [json.loads(s) for s in (run / "train_log.jsonl").read_text().splitlines()]
    return [d for d in lines if "total" in d]


@pytest.fixture
def restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path | str]:
    """Three 2-process runs of the recipe: straight to the end, stopped after one optimiser step, resumed."""
    root = tmp_path_factory.mktemp("ddp")
    config_path = root / "tiny.yaml"
    config_path.write_text(yaml.safe_dump(RECIPE), encoding="utf-8")
    out = {"straight_stdout": torchrun(config_path, root / "straight")}
    out["first_stdout"] = torchrun(config_path, root / "resumed", "--max-steps", "2")
    first = root / "first_step.pt"
    first.write_bytes((root / "resumed" / "last.pt").read_bytes())
    out["resume_stdout"] = torchrun(config_path, root / "resumed", "--resume")
    return out | {"straight": root / "straight", "resumed": root / "resumed", "first_step": first}


# -- pieces, in one process -------------------------------------------------------------------------------------
def test_the_environment_decides_the_world() -> None:
    assert ddp.context_from_env({}) == ddp.DistContext(1, 0, 0)
    ctx = ddp.context_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"})
    assert (ctx.world_size, ctx.rank, ctx.local_rank, ctx.enabled, ctx.is_main) == (4, 3, 1, True, False)
    with pytest.raises(ValueError):
        ddp.context_from_env({"WORLD_SIZE": "2", "RANK": "2"})
    assert ddp.rank_device(torch.device("cpu"), ctx) == torch.device("cpu")
    assert ddp.backend_for(torch.device("cpu")) == "gloo" and ddp.backend_for(torch.device("cuda", 0)) == "nccl"
    seeds = [ddp.rank_seed(7, r) for r in range(4)]
    assert seeds[0] == 7 and len(set(seeds)) == 4 and seeds == [ddp.rank_seed(7, r) for r in range(4)]


@pytest.mark.parametrize("world", [2, 3])
@pytest.mark.parametrize("start, steps", [(0, 7), (2, 7), (4, 16), (3, 3)])
def test_ranks_share_out_the_single_process_order(world: int, start: int, steps: int) -> None:
    """Interleaving the ranks' items gives the single-process items, then padding to whole groups."""
    order = np.random.default_rng(0).permutation(5)
    single = list(EpochSampler(order, start, steps))
    shares = [list(EpochSampler(order, start, steps, ddp.DistContext(world, r))) for r in range(world)]
    assert len({len(s) for s in shares}) == 1 and len(shares[0]) == -(-(steps - start) // world)
    interleaved = [i for group in zip(*shares) for i in group]
    assert interleaved[:len(single)] == single
    following = np.tile(order, 5)[steps:]  # padding: the items that follow in the (repeated) order
    assert interleaved[len(single):] == list(following[:len(interleaved) - len(single)])
    assert single == list(np.tile(order, 5)[start:steps])  # the single-process sampler is unchanged


def test_every_parameter_gets_a_gradient_before_the_detector_warm_up(tmp_path, restore_threads) -> None:
    """Why DDP runs with find_unused_parameters=False: w_det = 0 still puts the detector heads in the graph."""
    for detach in (False, True):
        config = recipe()
        config.loss = config.loss.model_copy(update={"detach_detectors": detach})
        trainer = Trainer(config, tmp_path / f"run{detach}", device="cpu", progress=False)
        trainer._build(resume=False)
        batch = next(iter(trainer._loader(0, 1)))
        out = trainer.model(batch.pyramid, detach_detectors=detach)
        terms = trainer.loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=0.0,
                             correspondences=batch.correspondences)
        terms["total"].backward()
        assert [n for n, p in trainer.model.named_parameters() if p.grad is None] == []


# -- two processes ------------------------------------------------------------------------------------------------
def test_one_optimiser_step_sums_the_two_ranks_pairs(runs, tmp_path, restore_threads) -> None:
    """p1 = p0 - lr * (g_a + g_b) - 2 lr wd p0: the first SGD step of rank 0's pair a and rank 1's pair b."""
    reference = Trainer(recipe(), tmp_path / "reference", device="cpu", progress=False)
    reference._build(resume=False)
    model = reference.model
    p0 = {n: p.detach().clone() for n, p in model.named_parameters()}
    grads = {n: torch.zeros_like(p) for n, p in p0.items()}
    losses = []
    for batch in reference._loader(0, 2):  # the single-process run's first two pairs
        model.zero_grad(set_to_none=True)
        out = model(batch.pyramid)
        terms = reference.loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=0.0,
                               correspondences=batch.correspondences)
        # The premise of the exact comparison: the loss sampled no correspondences (no RNG involved).
        assert int(terms["n_anchors"]) < RECIPE["loss"]["max_points"]
        terms["total"].backward()
        losses.append(float(terms["total"].detach()))
        for n, p in model.named_parameters():
            grads[n] += p.grad
    o = reference.config.optim
    expected = {n: p0[n] - o.lr * grads[n] - 2 * o.lr * o.weight_decay * p0[n] for n in p0}

    state = load_checkpoint(runs["first_step"])
    assert state["step"] == 2 and state["extra"]["world_size"] == 2
    moved = max(float((expected[n] - p0[n]).abs().max()) for n in p0)
    assert moved > 1e-3  # the tolerance below is far smaller than the step, and than a step of the wrong size
    for n in p0:
        torch.testing.assert_close(state["state_dict"][n], expected[n], rtol=1e-5, atol=1e-6, msg=n)
    # The logged loss of the step is the mean over the two ranks' pairs.
    first = train_losses(runs["resumed"])[0]
    assert first["step"] == 2 and first["pairs"] == 2
    assert first["total"] == pytest.approx(np.mean(losses), rel=1e-6)


def accumulate_groups(out: Path, world: int, lr_scale: float) -> dict[str, torch.Tensor]:
    """The recipe trained in this process the way ``world`` processes train it: each optimiser step sums the
    gradients of the next ``world`` pairs of the single-process order (fewer at an epoch's end), divides by
    ``world`` (DDP's average) and steps at ``lr_scale`` times the per-pair rate. Returns the final weights."""
    config = recipe()
    o = config.optim
    trainer = Trainer(config, out, device="cpu", progress=False)
    trainer._build(resume=False)
    for group in trainer.optimizer.param_groups:
        group["lr"] = o.lr * lr_scale
    step = 0
    while step < o.max_steps:
        trainer.epoch = step // o.epoch_steps
        weight = detector_weight(config.loss, trainer.epoch)
        batches = list(trainer._loader(0, o.epoch_steps))
        for g in range(0, len(batches), world):
            trainer.optimizer.zero_grad(set_to_none=True)
            for batch in batches[g:g + world]:
                out = trainer.net(batch.pyramid, detach_detectors=config.loss.detach_detectors)
                trainer.loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=weight,
                             generator=trainer.generator, correspondences=batch.correspondences)["total"].backward()
            for p in trainer.model.parameters():
                p.grad.div_(world)
            trainer.optimizer.step()
            step += len(batches[g:g + world])
        trainer.scheduler.step()
    return trainer.model.state_dict()


def test_two_processes_train_as_one_process_summing_their_pairs_per_step(runs, tmp_path, restore_threads) -> None:
    """The whole 2-process run (two epochs, short groups padded with zero weight, the detector warm-up, the lr
    decay) ends on the weights of one process that sums the same pairs' gradients two at a time and steps at
    twice the per-pair rate: bit for bit. With the step test above (such a step is two per-pair steps to first
    order in lr) this is what "2 processes follow the single-process curve per pair seen" rests on.

    Why weights and not the loss curve (this test compared the mean loss per pair within 1 % until session 12):
    on this tiny recipe the training trajectory is chaotic. KPConv's neighbour-count normalisation counts a
    neighbour when its feature row sums to > 0, a discontinuity its 2-channel convolutions cross often (with it
    switched off the runs still part after a few pairs), so in throwaway runs of this recipe a relative change
    of 1e-6 in the learning rate moved the mean loss of the 10 pairs by 2 % (lr 0.03: 4.006, 0.03 (1 + 1e-6):
    3.922, half the rate: 4.117), and a float-level change of the network's arithmetic (the same KPConv sums in
    another order) moved the 2-process run from +0.1 % to -0.8 % of the single-process one and the half-rate run
    from +2.8 % to +0.8 %: a band on the loss cannot separate a right scaling from a wrong one here. Bitwise
    equality can: dropping the lr scaling (or the averaging, or a group's pairs) changes the weights, which the
    last line checks. docs/TRAINING.md has the curves at scale (scripts/bench_ddp.py).
    """
    torch.set_num_threads(1)
    two = load_checkpoint(runs["straight"] / "last.pt")["state_dict"]
    summed = accumulate_groups(tmp_path / "summed", world=2, lr_scale=2.0)
    assert two.keys() == summed.keys()
    for name in two:
        assert torch.equal(two[name], summed[name]), name
    unscaled = accumulate_groups(tmp_path / "unscaled", world=2, lr_scale=1.0)
    assert max(float((two[n] - unscaled[n]).abs().max()) for n in two if two[n].is_floating_point()) > 1e-3


def test_only_rank_0_writes_and_checkpoints_load_weights_only(runs) -> None:
    straight = runs["straight"]
    assert sorted(p.name for p in straight.iterdir()) == ["best.pt", "last.pt", "train_log.jsonl"]
    state = torch.load(straight / "last.pt", map_location="cpu", weights_only=True)
    assert state["step"] == TOTAL and state["epoch"] == 2 and state["extra"]["world_size"] == 2
    generators = state["extra"]["generators"]
    assert len(generators) == 2 and not torch.equal(generators[0], generators[1])  # gathered from both ranks
    torch.load(straight / "best.pt", map_location="cpu", weights_only=True)
    lines = (straight / "train_log.jsonl").read_text().splitlines()
    assert len(lines) == len(set(lines)) == 6 + 2  # one line per optimiser step and per validation, once
    stdout = runs["straight_stdout"]
    assert stdout.count("model: ") == 1 and stdout.count(f'"step": {TOTAL}') == 1  # one report, rank 0's
    # The validated lr is per pair (optim.lr), although the optimiser runs at 2x it.
    assert state["extra"]["history"][0]["lr"] == pytest.approx(RECIPE["optim"]["lr"])
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(2 * RECIPE["optim"]["lr"] * 0.95 ** 2)


def test_a_resumed_two_process_run_ends_where_an_uninterrupted_one_does(runs) -> None:
    a = torch.load(runs["straight"] / "last.pt", map_location="cpu", weights_only=True)
    b = torch.load(runs["resumed"] / "last.pt", map_location="cpu", weights_only=True)
    assert a["step"] == b["step"] == TOTAL and a["epoch"] == b["epoch"] == 2
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    for ga, gb in zip(a["extra"]["generators"], b["extra"]["generators"]):
        assert torch.equal(ga, gb)
    # The resumed run's steps continue the interrupted one's: 2 | 4, 5, 7, ...
    assert [d["step"] for d in train_losses(runs["resumed"])] == [2, 4, 5, 7, 9, 10]
    assert [d["step"] for d in a["extra"]["history"]] == [5, 10]
    assert [d["step"] for d in b["extra"]["history"]] == [2, 5, 10]  # a stopped run validates where it stops
