"""Data-parallel training under ``torchrun``: the process-group plumbing, kept out of the trainer's loop.

``hd2reg train`` is the same command with or without torchrun. ``torchrun --nproc-per-node W -m hd2reg_ros.cli
train ...`` starts W processes and sets WORLD_SIZE / RANK / LOCAL_RANK (and MASTER_ADDR / MASTER_PORT) in each
one's environment; :func:`context_from_env` reads them. Without them (or with WORLD_SIZE=1) every helper here is
the identity: no process group, no collective, no DDP wrapper, so a plain run is exactly the single-process
trainer.

What the trainer builds on (docs/TRAINING.md, "Distributed training", has the user's view):

- Backend: gloo on CPU, NCCL on CUDA, where process ``LOCAL_RANK`` takes GPU ``cuda:LOCAL_RANK``.
- One optimiser step takes one pair on each rank: W pairs, gradients averaged by DDP. The trainer's ``step``
  counts pairs, not optimiser steps, and the learning rate is multiplied by W (the linear scaling rule), so
  one optimiser step of W pairs moves the weights as W single-process steps do to first order
  (``-lr * sum of the W gradients``, weight decay included). The same YAML then means the same pairs, epochs,
  learning-rate schedule, validations and checkpoint cadence at any W; only the wall time changes.
- Sharding: the single-process run takes items ``start, start+1, ...`` of the epoch's seeded order; rank r
  takes items ``start+r, start+r+W, ...`` (:func:`rank_items`), so optimiser step k consumes the k-th group of W
  consecutive items, the same items a single process consumes at steps ``kW .. kW+W-1``. An epoch whose length
  is not a multiple of W ends with a short group: ranks beyond its end train on padding (the next items of the
  order) with zero loss weight, so every rank joins every all-reduce.
- Randomness: model initialisation is seeded identically everywhere (and DDP broadcasts rank 0's weights
  anyway); a pair and its augmentation are a pure function of (index, epoch), so the ranks' disjoint items
  give distinct, deterministic augmentations in any DataLoader worker; the loss's correspondence sampling has
  one ``torch.Generator`` per rank, seeded by :func:`rank_seed` (rank 0 keeps the single-process seed), and
  every rank's state goes into the checkpoint, so ``--resume`` continues every rank's stream.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

# Generous: the other ranks wait in a collective while rank 0 validates or writes a checkpoint.
TIMEOUT = timedelta(minutes=30)


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in a data-parallel run (``world_size`` 1: not distributed)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs, the progress bar and validates."""
        return self.rank == 0


def context_from_env(environ: Mapping[str, str] | None = None) -> DistContext:
    """The run's :class:`DistContext` from torchrun's WORLD_SIZE / RANK / LOCAL_RANK (absent: one process)."""
    env = os.environ if environ is None else environ
    world = int(env.get("WORLD_SIZE", "1"))
    rank = int(env.get("RANK", "0"))
    local = int(env.get("LOCAL_RANK", str(rank)))
    if world < 1 or not 0 <= rank < world or local < 0:
        raise ValueError(f"inconsistent distributed environment: WORLD_SIZE={world} RANK={rank} LOCAL_RANK={local}")
    return DistContext(world, rank, local)


def rank_device(device: torch.device, ctx: DistContext) -> torch.device:
    """The device of this rank: a CUDA request means ``cuda:LOCAL_RANK`` (one GPU per process); CPU unchanged."""
    if device.type != "cuda" or not ctx.enabled:
        return device
    if ctx.local_rank >= torch.cuda.device_count():
        raise ValueError(f"LOCAL_RANK {ctx.local_rank} has no GPU ({torch.cuda.device_count()} visible): start "
                         "torchrun with --nproc-per-node at most the number of GPUs")
    return torch.device("cuda", ctx.local_rank)


def backend_for(device: torch.device) -> str:
    """NCCL for CUDA tensors, gloo for CPU tensors."""
    return "nccl" if device.type == "cuda" else "gloo"


@contextmanager
def process_group(ctx: DistContext, device: torch.device) -> Iterator[None]:
    """The default process group for the duration of a run, destroyed after it.

    Nothing happens when ``ctx`` is not distributed, or when the caller already set a group up (it owns it).
    """
    if not ctx.enabled or dist.is_initialized():
        yield
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend_for(device), rank=ctx.rank, world_size=ctx.world_size, timeout=TIMEOUT,
                            device_id=device if device.type == "cuda" else None)
    try:
        yield
    finally:
        dist.destroy_process_group()


def wrap_model(model: nn.Module, ctx: DistContext, device: torch.device) -> nn.Module:
    """``model`` itself when not distributed, else a DDP wrapper that averages gradients over the ranks.

    ``find_unused_parameters=False``: every parameter is in every step's graph, before the detector warm-up too
    (the ranking terms enter the loss multiplied by w_det = 0, and their empty-input branch keeps the graph;
    test/train/test_distributed.py checks it), so the per-step graph traversal that flag costs buys nothing.
    ``forward_sync_buffers=False``: the only buffers are the KPConv kernel points, constant after DDP's initial
    broadcast of rank 0's parameters and buffers (``init_sync``; ranks > 0 build their model without computing
    kernel points and receive rank 0's here), so re-broadcasting them before every forward is waste.
    """
    if not ctx.enabled:
        return model
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, output_device=device.index if ids else None,
                                   find_unused_parameters=False, forward_sync_buffers=False)


def all_reduce_sum(tensor: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Sum ``tensor`` over the ranks, in place (the identity in a single process); returns it."""
    if ctx.enabled:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def barrier(ctx: DistContext) -> None:
    """Wait for every rank (nothing in a single process)."""
    if ctx.enabled:
        dist.barrier()


def broadcast_object(obj: Any, ctx: DistContext) -> Any:
    """Rank 0's ``obj`` on every rank (picklable objects: metrics, neighbour limits)."""
    if not ctx.enabled:
        return obj
    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(obj: Any, ctx: DistContext) -> list[Any]:
    """Every rank's ``obj``, in rank order, on every rank (``[obj]`` in a single process)."""
    if not ctx.enabled:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s loss generator: ``seed`` itself on rank 0 (a single-process run and rank 0
    draw the same stream), a SeedSequence child of (seed, rank) on the others (distinct, deterministic)."""
    if rank == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(rank)]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def rank_items(items: np.ndarray, start: int, steps: int, ctx: DistContext) -> np.ndarray:
    """Rank ``ctx.rank``'s share of ``items[start:steps]``: every W-th item from ``start + rank``.

    ``items`` must extend past ``steps`` by up to W - 1 entries when ``steps - start`` is not a multiple of W:
    those pad the last group (each rank gets ``ceil((steps - start) / W)`` items; see :func:`padded_end`).
    """
    end = padded_end(start, steps, ctx.world_size)
    if len(items) < end:
        raise ValueError(f"need {end} items to shard [{start}, {steps}) over {ctx.world_size} ranks, "
                         f"got {len(items)}")
    return items[start + ctx.rank:end:ctx.world_size]


def padded_end(start: int, steps: int, world_size: int) -> int:
    """``steps`` rounded up so that ``[start, end)`` is whole groups of ``world_size`` items."""
    n = max(steps - start, 0)
    return start + -(-n // world_size) * world_size
