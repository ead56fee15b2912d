"""The training engine: data, model, loss, SGD, validation, detector policy, atomic checkpoints and resume.

One step = one pair (batch size 1, as in the reference). Pyramids are built in DataLoader workers by
``PairCollator`` so the two cores overlap data preparation and back-propagation. The sample order is a seeded
permutation per epoch, so a resumed run continues exactly where the interrupted one stopped.

Under ``torchrun`` the same command trains data-parallel (:mod:`.distributed`): an optimiser step takes one pair
per rank, ``step`` still counts pairs (it advances by the world size W per optimiser step), the learning rate is
scaled by W, and only rank 0 validates and writes checkpoints, logs and the progress bar.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from ..config import LossSection, ModelConfig, TrainConfig
from ..data.json_strict import dumps_strict
from ..model.checkpoint import load_checkpoint, save_checkpoint
from ..model.device import resolve_device
from ..model.hd2reg import HD2RegNet, parameter_count
from ..model.packaged import resolve_checkpoint
from ..model.losses import HD2RegLoss, LossConfig
from ..model.pyramid import calibrate_neighbor_limits
from . import distributed as ddp
from .augment import AugmentConfig
from .collate import PairCollator
from .kitti_pairs import KittiPairDataset
from .precomputed_pairs import PrecomputedPairs
from .synthetic_pairs import SyntheticPairDataset, WorldBlockSampler
from .threedmatch_pairs import ThreeDMatchPairDataset
from .validate import validate

LOSS_KEYS = ("circle_low", "circle_high", "overlap", "rank_low", "rank_high", "total")
SHORT = {"circle_low": "L_FL", "circle_high": "L_FH", "overlap": "L_O", "rank_low": "L_mL", "rank_high": "L_mH",
         "total": "L", "recall_high": "recall"}


def detector_weight(loss: LossSection, epoch: int, last_val_inlier_ratio: float | None = None) -> float:
    """The detector (ranking) loss weight w_sal for ``epoch`` under ``loss.detector_policy``.

    'warmup' (the paper): 0 for the first ``loss.warmup_epochs`` epochs, then 1. 'inlier_ratio': 1 iff the last
    validation inlier ratio is > ``loss.inlier_ratio_threshold``; 0 before the first validation, and it can
    switch back off. The released code switches on its validation recall > 0.3 instead, which the trainer's
    validation does not compute (it runs no loss).

    Args:
        loss: the loss section of the training configuration.
        epoch: 0-based index of the epoch about to be trained.
        last_val_inlier_ratio: the validation ``inlier_ratio`` measured after the previous epoch (None before any).

    Returns:
        0.0 or 1.0.
    """
    if loss.detector_policy == "warmup":
        return 1.0 if epoch >= loss.warmup_epochs else 0.0
    return 1.0 if last_val_inlier_ratio is not None and last_val_inlier_ratio > loss.inlier_ratio_threshold else 0.0


def build_datasets(config: TrainConfig, loss: LossConfig) -> tuple[Dataset, Dataset]:
    """(train, validation) pair datasets from the data section."""
    d, voxel = config.data, config.model.first_voxel
    indoor = config.model.name == "indoor"
    augment = (AugmentConfig.for_indoor() if indoor else AugmentConfig.for_lidar()) if d.augment else None
    common = dict(voxel=voxel, max_points=d.max_points)
    if d.source == "synthetic":
        ranges = [tuple(r) for r in d.distance_ranges]
        kw = dict(styles=list(d.styles), sensors=list(d.sensors), distance_ranges=ranges,
                  pairs_per_world=d.pairs_per_world, min_correspondences=d.min_correspondences,
                  overlap_radius=loss.overlap_radius, turned_fraction=d.turned_fraction,
                  max_turn_deg=d.max_turn_deg, max_tilt_deg=d.max_tilt_deg, **common)
        train = SyntheticPairDataset(seeds=list(d.train_seeds), augment=augment, **kw)
        val = SyntheticPairDataset(seeds=list(d.val_seeds), augment=None, **kw)
    elif d.source == "kitti":
        train = KittiPairDataset([Path(p) for p in d.paths], augment=augment, **common)
        val = KittiPairDataset([Path(p) for p in (d.val_paths or d.paths)], augment=None, **common)
    else:
        train = ThreeDMatchPairDataset([Path(p) for p in d.paths], augment=augment, **common)
        val = ThreeDMatchPairDataset([Path(p) for p in (d.val_paths or d.paths)], augment=None, **common)
    n_val = min(d.val_pairs, len(val))
    return train, PrecomputedPairs(val, indices=_spread(len(val), n_val))


def _spread(n: int, k: int) -> list[int]:
    """k indices spread evenly over range(n) (validation should see every world, not the first few pairs)."""
    return sorted({int(i) for i in np.linspace(0, n - 1, k)}) if k > 0 else []


def epoch_order(dataset: Dataset, seed: int, epoch: int) -> np.ndarray:
    """The item order of one epoch, a function of (seed, epoch) only. Synthetic pairs come a few worlds at a
    time (``WorldBlockSampler``) so each worker's world cache stays warm; other datasets are simply shuffled."""
    if isinstance(dataset, SyntheticPairDataset):
        sampler = WorldBlockSampler(dataset, seed=seed)
        sampler.set_epoch(epoch)
        return np.fromiter(iter(sampler), dtype=np.int64)
    return np.random.default_rng([seed, epoch]).permutation(len(dataset))


class EpochSampler(Sampler[int]):
    """Steps ``start..steps`` of an epoch's order (repeated when an epoch has more steps than items), or under
    DDP this rank's share of them (:func:`.distributed.rank_items`, the last group padded): resume continues
    exactly where an interrupted run stopped."""

    def __init__(self, order: np.ndarray, start: int, steps: int, ctx: ddp.DistContext = ddp.DistContext()):
        if len(order):
            reps = math.ceil(ddp.padded_end(start, steps, ctx.world_size) / len(order))
            self.items = ddp.rank_items(np.tile(order, max(reps, 1)), start, steps, ctx)
        else:
            self.items = np.zeros(0, dtype=np.int64)

    def __iter__(self):
        return iter(int(i) for i in self.items)

    def __len__(self) -> int:
        return len(self.items)


class Trainer:
    """``Trainer(config, out_dir, device).run(max_steps=None, resume=False) -> metrics``."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, device: str = "auto", progress: bool = True):
        self.config = config
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.dist = ddp.context_from_env()  # world size 1 unless started by torchrun
        self.device = ddp.rank_device(resolve_device(device), self.dist)
        self.progress = progress and self.dist.is_main
        if config.optim.threads:
            torch.set_num_threads(config.optim.threads)
        torch.manual_seed(config.optim.seed)
        self.loss_config = LossConfig.resolve(config.loss, config.model.name, config.model.first_voxel)
        self.train_set, self.val_set = build_datasets(config, self.loss_config)
        self.model_config = config.model
        self.step = 0
        self.epoch = 0
        self.last_val_inlier_ratio: float | None = None
        self.best_rr = -1.0
        self.history: list[dict] = []

    @property
    def is_main(self) -> bool:
        """Whether this process reports (rank 0, or the only process)."""
        return self.dist.is_main

    # -- set-up -------------------------------------------------------------------------------------------------
    def _calibrate(self) -> ModelConfig:
        if self.model_config.neighbor_limits:
            return self.model_config
        m = self.model_config
        n = min(len(self.train_set), 12)
        pairs = ((s.src_input, s.tgt_input) for s in (self.train_set[i] for i in _spread(len(self.train_set), n)))
        limits = calibrate_neighbor_limits(pairs, m.num_layers, m.first_voxel, m.conv_radius)
        return m.model_copy(update={"neighbor_limits": [int(v) for v in limits]})

    def _build(self, resume: bool) -> None:
        ckpt_path = self.out / "last.pt"
        state = load_checkpoint(ckpt_path) if resume and ckpt_path.exists() else None
        init = None
        if state is not None:
            self.model_config = ModelConfig.model_validate(state["model_config"])
        elif self.config.optim.init_from:
            init = load_checkpoint(resolve_checkpoint(self.config.optim.init_from))  # a path or a packaged name
            # The recipe's architecture, the initial model's calibrated limits (the weights do not depend on them).
            limits = self.model_config.neighbor_limits or init["model_config"]["neighbor_limits"]
            self.model_config = self.model_config.model_copy(update={"neighbor_limits": list(limits)})
        else:
            # Rank 0 calibrates (it reads a dozen pairs), the others take its limits.
            self.model_config = ddp.broadcast_object(self._calibrate() if self.is_main else None, self.dist)
        # The kernel points' optimisation (seconds on 2 cores) only where nothing overwrites them: a loaded state
        # dict holds them, and DDP gives ranks > 0 rank 0's buffers when it wraps the model.
        fresh = state is None and init is None and self.is_main
        self.model = HD2RegNet(self.model_config, kernel_points=fresh).to(self.device)
        if init is not None:
            try:
                self.model.load_state_dict(init["state_dict"])
            except RuntimeError as exc:
                raise ValueError(f"optim.init_from {self.config.optim.init_from} does not fit the recipe's "
                                 f"model: {exc}") from None
        self.loss = HD2RegLoss(self.loss_config)
        o, world = self.config.optim, self.dist.world_size
        # optim.lr is per pair; an optimiser step averages W pairs' gradients, so it takes W times the rate.
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=o.lr * world, momentum=o.momentum,
                                         weight_decay=o.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=o.lr_decay)
        self.generator = torch.Generator().manual_seed(ddp.rank_seed(o.seed, self.dist.rank))
        if state is not None:
            self.model.load_state_dict(state["state_dict"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.step, self.epoch = int(state["step"]), int(state["epoch"])
            extra = state.get("extra") or {}
            # "last_val_recall": the key of checkpoints written before the policy was named for what it reads.
            self.last_val_inlier_ratio = extra.get("last_val_inlier_ratio", extra.get("last_val_recall"))
            self.best_rr = float(extra.get("best_rr", -1.0))
            self.history = list(extra.get("history", []))
            self._rescale_lr(world / int(extra.get("world_size", 1)))
            generators = extra.get("generators") or ([extra["generator"]] if "generator" in extra else [])
            if len(generators) == world:
                self.generator.set_state(generators[self.dist.rank])
            elif generators and self.dist.is_main:
                # Another world size: the pair order continues exactly, rank 0 keeps its stream, the other
                # ranks' correspondence draws start afresh.
                self.generator.set_state(generators[0])
        self.net = ddp.wrap_model(self.model, self.dist, self.device)
        m = self.model_config
        self.collator = PairCollator(m.num_layers, m.first_voxel, m.conv_radius, m.neighbor_limits,
                                     self.loss_config.overlap_radius)

    def _rescale_lr(self, factor: float) -> None:
        """Resuming at another world size: the optimiser's rate is per W pairs (see ``_build``)."""
        if factor == 1.0:
            return
        for group in self.optimizer.param_groups:
            group["initial_lr"] = group.get("initial_lr", group["lr"]) * factor
            group["lr"] *= factor
        self.scheduler.base_lrs = [lr * factor for lr in self.scheduler.base_lrs]

    def _pair_lr(self) -> float:
        """The learning rate per pair (what optim.lr sets), whatever the world size."""
        return self.optimizer.param_groups[0]["lr"] / self.dist.world_size

    def _save(self, name: str, metrics: dict | None = None) -> Path | None:
        """Write a checkpoint from rank 0; every rank must call it (the ranks' generator states are gathered)."""
        generators = ddp.gather_objects(self.generator.get_state(), self.dist)
        if not self.is_main:
            return None
        return save_checkpoint(
            self.out / name, self.model, self.model_config, optimizer=self.optimizer, scheduler=self.scheduler,
            step=self.step, epoch=self.epoch, metrics=metrics or (self.history[-1] if self.history else {}),
            train_config=self.config.model_dump(),
            extra={"last_val_inlier_ratio": self.last_val_inlier_ratio, "best_rr": self.best_rr,
                   "history": self.history, "generator": generators[0], "generators": generators,
                   "world_size": self.dist.world_size})

    def _loader(self, start: int, steps: int) -> DataLoader:
        d = self.config.data
        if hasattr(self.train_set, "set_epoch"):
            self.train_set.set_epoch(self.epoch)  # fresh augmentation each epoch (workers are re-created)
        sampler = EpochSampler(epoch_order(self.train_set, self.config.optim.seed, self.epoch), start, steps,
                               self.dist)
        return DataLoader(self.train_set, batch_size=1, sampler=sampler, collate_fn=self.collator,
                          num_workers=d.num_workers, persistent_workers=False,
                          prefetch_factor=2 if d.num_workers else None)

    # -- loop ---------------------------------------------------------------------------------------------------
    def validate(self) -> dict:
        batches = (self.collator([self.val_set[i]]) for i in range(len(self.val_set)))
        voxel = self.model_config.first_voxel
        return validate(self.model, batches, self.device, inlier_threshold=2 * voxel,
                        ransac_distance=2 * voxel, seed=self.config.optim.seed)

    def train_step(self, batch, detector_weight: float, real: bool = True) -> dict[str, float] | None:
        """One SGD step; returns the loss terms, or None when the step was skipped (non-finite loss or gradient).

        Under DDP every rank calls this once per optimiser step and the returned terms are the means over the
        ranks' pairs; ``real=False`` marks a padding pair (see :mod:`.distributed`): it joins the gradient
        all-reduce with zero weight and is left out of the means. Skipping is decided alike on every rank.
        """
        batch = batch.to(self.device)
        out = self.net(batch.pyramid, detach_detectors=self.config.loss.detach_detectors)
        terms = self.loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=detector_weight,
                          generator=self.generator, correspondences=batch.correspondences)
        self.optimizer.zero_grad(set_to_none=True)
        keys = [k for k in (*LOSS_KEYS, "recall_high") if k in terms]
        values = torch.stack([terms[k].detach().to(torch.float64) for k in keys])
        # [sum of the terms over real pairs, number of real pairs]: one small all-reduce that also tells every
        # rank whether any rank's loss is non-finite.
        summed = ddp.all_reduce_sum(torch.cat([values if real else torch.zeros_like(values),
                                               values.new_tensor([float(real)])]), self.dist)
        if not torch.isfinite(summed[keys.index("total")]):
            return None
        total = terms["total"] if real else terms["total"] * 0.0
        total.backward()  # DDP averages the gradients over the ranks here
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if any(not torch.isfinite(g).all() for g in grads):  # the reference's NaN guard: skip, do not step
            self.optimizer.zero_grad(set_to_none=True)
            return None
        self.optimizer.step()
        means = (summed[:-1] / summed[-1]).tolist()
        return dict(zip(keys, means)) | ({} if "recall_high" in terms else {"recall_high": float("nan")})

    def run(self, max_steps: int | None = None, resume: bool = False) -> dict:
        """Train to ``max_steps`` pairs (default and cap: ``optim.max_steps``), from ``last.pt`` if ``resume``.

        Returns the last validation's metrics (on every rank under DDP)."""
        with ddp.process_group(self.dist, self.device):
            metrics = self._run(max_steps, resume)
            ddp.barrier(self.dist)  # no rank leaves the group before rank 0 has written its last checkpoint
            return metrics

    def _run(self, max_steps: int | None, resume: bool) -> dict:
        self._build(resume)
        o, world = self.config.optim, self.dist.world_size
        target = min(max_steps, o.max_steps) if max_steps else o.max_steps
        log = open(self.out / "train_log.jsonl", "a", encoding="utf-8") if self.is_main else None

        def write(record: dict) -> None:
            if log is not None:
                log.write(dumps_strict(record) + "\n")
                log.flush()

        if self.is_main:
            parallel = f", {world} processes ({ddp.backend_for(self.device)}), {world} pairs per optimiser step" \
                if self.dist.enabled else ""
            print(f"model: {parameter_count(self.model):,} parameters, neighbour limits "
                  f"{self.model_config.neighbor_limits}, device {self.device}{parallel}; steps {self.step} -> "
                  f"{target}")
        bar = tqdm(total=target, initial=self.step, disable=not self.progress, unit="step", desc="train")
        skipped = 0
        try:
            while self.step < target:
                start = self.step % o.epoch_steps
                steps_this_epoch = min(o.epoch_steps, start + (target - self.step))
                w = detector_weight(self.config.loss, self.epoch, self.last_val_inlier_ratio)
                t0 = time.perf_counter()
                for g, batch in enumerate(self._loader(start, steps_this_epoch)):
                    # Optimiser step g takes pairs start + gW .. start + gW + W - 1 (short at the epoch's end).
                    pairs = min(world, steps_this_epoch - start - g * world)
                    terms = self.train_step(batch, w, real=self.dist.rank < pairs)
                    previous, self.step = self.step, self.step + pairs
                    bar.update(pairs)
                    if terms is None:
                        skipped += pairs
                    else:
                        bar.set_postfix({SHORT[k]: f"{v:.3f}" for k, v in terms.items() if k in SHORT})
                        write({"step": self.step, "epoch": self.epoch, "w_det": w, **terms,
                               **({"pairs": pairs} if self.dist.enabled else {}),
                               "sec": round(time.perf_counter() - t0, 3)})
                    t0 = time.perf_counter()
                    if self.step // o.checkpoint_every > previous // o.checkpoint_every:
                        self._save("last.pt")
                if self.step % o.epoch_steps == 0 or self.step >= target:
                    # Rank 0 validates (the numbers of a single-process run: one RNG over the pairs in order);
                    # the others wait for its metrics, which the inlier-ratio detector policy reads.
                    metrics = None
                    if self.is_main:
                        metrics = {"step": self.step, "epoch": self.epoch, "skipped_steps": skipped,
                                   "lr": self._pair_lr(), **self.validate()}
                    metrics = ddp.broadcast_object(metrics, self.dist)
                    self.history.append(metrics)
                    self.last_val_inlier_ratio = metrics.get("inlier_ratio")
                    write({"validation": metrics})
                    if self.is_main:
                        tqdm.write(f"validation @ {self.step}: " + ", ".join(
                            f"{k} {v:.3f}" for k, v in metrics.items() if isinstance(v, float)))
                    if self.step % o.epoch_steps == 0:
                        self.epoch += 1
                        self.scheduler.step()
                    if metrics.get("rr", 0.0) is not None and (metrics.get("rr") or 0.0) >= self.best_rr:
                        self.best_rr = float(metrics.get("rr") or 0.0)
                        self._save("best.pt", metrics)
                    self._save("last.pt", metrics)
        finally:
            bar.close()
            if log is not None:
                log.close()
        return self.history[-1] if self.history else {}
