"""The training engine: data, model, loss, SGD, validation, detector policy, atomic checkpoints and resume.

One step = one pair (batch size 1, as in the reference). Pyramids are built in DataLoader workers by
``PairCollator`` so the two cores overlap data preparation and back-propagation. The sample order is a seeded
permutation per epoch, so a resumed run continues exactly where the interrupted one stopped.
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
from ..model.losses import HD2RegLoss, LossConfig
from ..model.pyramid import calibrate_neighbor_limits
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
                  overlap_radius=loss.overlap_radius, **common)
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
    """Steps ``start..steps`` of an epoch's order (repeated when an epoch has more steps than items): resume
    continues exactly where an interrupted run stopped."""

    def __init__(self, order: np.ndarray, start: int, steps: int):
        reps = math.ceil(steps / len(order)) if len(order) else 0
        self.items = np.tile(order, max(reps, 1))[start:steps] if len(order) else np.zeros(0, dtype=np.int64)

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
        self.device = resolve_device(device)
        self.progress = progress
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
            init = load_checkpoint(self.config.optim.init_from)
            # The recipe's architecture, the initial model's calibrated limits (the weights do not depend on them).
            limits = self.model_config.neighbor_limits or init["model_config"]["neighbor_limits"]
            self.model_config = self.model_config.model_copy(update={"neighbor_limits": list(limits)})
        else:
            self.model_config = self._calibrate()
        self.model = HD2RegNet(self.model_config).to(self.device)
        if init is not None:
            try:
                self.model.load_state_dict(init["state_dict"])
            except RuntimeError as exc:
                raise ValueError(f"optim.init_from {self.config.optim.init_from} does not fit the recipe's "
                                 f"model: {exc}") from None
        self.loss = HD2RegLoss(self.loss_config)
        o = self.config.optim
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=o.lr, momentum=o.momentum,
                                         weight_decay=o.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=o.lr_decay)
        self.generator = torch.Generator().manual_seed(o.seed)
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
            if "generator" in extra:
                self.generator.set_state(extra["generator"])
        m = self.model_config
        self.collator = PairCollator(m.num_layers, m.first_voxel, m.conv_radius, m.neighbor_limits,
                                     self.loss_config.overlap_radius)

    def _save(self, name: str, metrics: dict | None = None) -> Path:
        return save_checkpoint(
            self.out / name, self.model, self.model_config, optimizer=self.optimizer, scheduler=self.scheduler,
            step=self.step, epoch=self.epoch, metrics=metrics or (self.history[-1] if self.history else {}),
            train_config=self.config.model_dump(),
            extra={"last_val_inlier_ratio": self.last_val_inlier_ratio, "best_rr": self.best_rr,
                   "history": self.history, "generator": self.generator.get_state()})

    def _loader(self, start: int, steps: int) -> DataLoader:
        d = self.config.data
        if hasattr(self.train_set, "set_epoch"):
            self.train_set.set_epoch(self.epoch)  # fresh augmentation each epoch (workers are re-created)
        sampler = EpochSampler(epoch_order(self.train_set, self.config.optim.seed, self.epoch), start, steps)
        return DataLoader(self.train_set, batch_size=1, sampler=sampler, collate_fn=self.collator,
                          num_workers=d.num_workers, persistent_workers=False,
                          prefetch_factor=2 if d.num_workers else None)

    # -- loop ---------------------------------------------------------------------------------------------------
    def validate(self) -> dict:
        batches = (self.collator([self.val_set[i]]) for i in range(len(self.val_set)))
        voxel = self.model_config.first_voxel
        return validate(self.model, batches, self.device, inlier_threshold=2 * voxel,
                        ransac_distance=2 * voxel, seed=self.config.optim.seed)

    def train_step(self, batch, detector_weight: float) -> dict[str, float] | None:
        """One SGD step; returns the loss terms, or None when the step was skipped (non-finite gradient)."""
        batch = batch.to(self.device)
        out = self.model(batch.pyramid, detach_detectors=self.config.loss.detach_detectors)
        terms = self.loss(batch.src, batch.tgt, batch.T_tgt_src, out, detector_weight=detector_weight,
                          generator=self.generator, correspondences=batch.correspondences)
        self.optimizer.zero_grad(set_to_none=True)
        total = terms["total"]
        if not torch.isfinite(total):
            return None
        total.backward()
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if any(not torch.isfinite(g).all() for g in grads):  # the reference's NaN guard: skip, do not step
            self.optimizer.zero_grad(set_to_none=True)
            return None
        self.optimizer.step()
        return {k: float(terms[k].detach()) for k in LOSS_KEYS if k in terms} | {
            "recall_high": float(terms["recall_high"]) if "recall_high" in terms else float("nan")}

    def run(self, max_steps: int | None = None, resume: bool = False) -> dict:
        self._build(resume)
        o = self.config.optim
        target = min(max_steps, o.max_steps) if max_steps else o.max_steps
        log = open(self.out / "train_log.jsonl", "a", encoding="utf-8")
        print(f"model: {parameter_count(self.model):,} parameters, neighbour limits "
              f"{self.model_config.neighbor_limits}, device {self.device}; steps {self.step} -> {target}")
        bar = tqdm(total=target, initial=self.step, disable=not self.progress, unit="step", desc="train")
        skipped = 0
        try:
            while self.step < target:
                start = self.step % o.epoch_steps
                steps_this_epoch = min(o.epoch_steps, start + (target - self.step))
                w = detector_weight(self.config.loss, self.epoch, self.last_val_inlier_ratio)
                t0 = time.perf_counter()
                for batch in self._loader(start, steps_this_epoch):
                    terms = self.train_step(batch, w)
                    self.step += 1
                    bar.update(1)
                    if terms is None:
                        skipped += 1
                    else:
                        bar.set_postfix({SHORT[k]: f"{v:.3f}" for k, v in terms.items() if k in SHORT})
                        log.write(dumps_strict({"step": self.step, "epoch": self.epoch, "w_det": w, **terms,
                                              "sec": round(time.perf_counter() - t0, 3)}) + "\n")
                        log.flush()
                    t0 = time.perf_counter()
                    if self.step % o.checkpoint_every == 0:
                        self._save("last.pt")
                if self.step % o.epoch_steps == 0 or self.step >= target:
                    metrics = {"step": self.step, "epoch": self.epoch, "skipped_steps": skipped,
                               "lr": self.optimizer.param_groups[0]["lr"], **self.validate()}
                    self.history.append(metrics)
                    self.last_val_inlier_ratio = metrics.get("inlier_ratio")
                    log.write(dumps_strict({"validation": metrics}) + "\n")
                    log.flush()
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
            log.close()
        return self.history[-1] if self.history else {}
