"""Checkpoint files: atomic writes, ``torch.load(weights_only=True)`` reads, and a clear refusal of anything else.

A checkpoint is a plain dict of tensors and primitive values (so the restricted unpickler accepts it):
``format``/``version``, the model configuration (neighbour limits included), the model state dict (its KPConv
kernel points are buffers, so they travel with it), optional optimiser/scheduler state and step counters for
resuming, validation metrics, the training configuration and the git revision that produced it.
"""

from __future__ import annotations

import datetime
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..config import ModelConfig

FORMAT = "hd2reg_ros.checkpoint"
VERSION = 1
REQUIRED_KEYS = ("format", "version", "model_config", "state_dict")


class CheckpointError(ValueError):
    """The file is missing, unreadable, or not an hd2reg_ros checkpoint."""


def git_revision() -> str:
    """HEAD of the repository this package lives in, or 'unknown' (installed copies have no .git)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save_checkpoint(path: str | Path, model: nn.Module, model_config: ModelConfig, *,
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any = None, step: int = 0,
                    epoch: int = 0, metrics: dict | None = None, train_config: dict | None = None,
                    extra: dict | None = None) -> Path:
    """Write atomically (temporary file in the same folder, then rename): a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": model_config.model_dump(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "epoch": int(epoch),
        "metrics": dict(metrics or {}),
        "train_config": train_config,
        "git_revision": git_revision(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "extra": dict(extra or {}),
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a checkpoint shipped as package data must be readable
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read with the restricted unpickler (``weights_only=True``) and check it is one of ours."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types (UnpicklingError, RuntimeError, EOFError...)
        raise CheckpointError(f"{path} is not a loadable checkpoint: {type(e).__name__}: {e}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT or any(k not in data for k in REQUIRED_KEYS):
        raise CheckpointError(f"{path} is not an hd2reg_ros checkpoint (missing format or model keys)")
    if int(data["version"]) > VERSION:
        raise CheckpointError(f"{path} has checkpoint version {data['version']}; this code reads <= {VERSION}")
    return data


def model_from_checkpoint(data: dict, device: str | torch.device = "cpu"):
    """Build the HD2Reg network described by a loaded checkpoint and load its weights (strict)."""
    from .hd2reg import HD2RegNet

    config = ModelConfig.model_validate(data["model_config"])
    # Every parameter and buffer (kernel points included) comes from the state dict: built on the meta device
    # (no initialisation) and without optimising kernel dispositions, then assigned (~0.3 s of start-up).
    with torch.device("meta"):
        model = HD2RegNet(config, kernel_points=False)
    try:
        model.load_state_dict(data["state_dict"], strict=True, assign=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint weights do not fit its own model configuration: {e}") from e
    return model.to(device).eval(), config


def sha256(path: str | Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_model(run_checkpoint: str | Path, out: str | Path, notes: dict | None = None) -> tuple[Path, Path]:
    """Write an inference checkpoint (weights, model configuration, metrics; no optimiser state) and its card
    ``<out>.json`` (training configuration, data seeds, steps, validation history, sha256 of the weights)."""
    import json

    data = load_checkpoint(run_checkpoint)
    model, config = model_from_checkpoint(data)
    extra = data.get("extra") or {}
    out = save_checkpoint(out, model, config, step=data["step"], epoch=data["epoch"], metrics=data["metrics"],
                          train_config=data.get("train_config"),
                          extra={"history": extra.get("history", []), "source_git_revision": data["git_revision"]})
    train = data.get("train_config") or {}
    card = {
        "file": out.name,
        "sha256": sha256(out),
        "parameters": sum(p.numel() for p in model.parameters()),
        "model_config": config.model_dump(),
        "steps": int(data["step"]),
        "epochs": int(data["epoch"]),
        "trained_by_git_revision": data["git_revision"],
        "data": train.get("data"),
        "optim": train.get("optim"),
        "loss": train.get("loss"),
        "validation": data["metrics"],
        "validation_history": extra.get("history", []),
        **(notes or {}),
    }
    card_path = out.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return out, card_path
