"""Device selection shared by training and inference: 'auto' picks CUDA when present, never assumes it."""

from __future__ import annotations

import torch


def resolve_device(name: str) -> torch.device:
    """'auto' | 'cpu' | 'cuda' -> torch.device; asking for CUDA without a device is an error, not a fallback."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA device is available")
    return torch.device(name)


def synchronize(device: torch.device | None) -> None:
    """Wait for the device's queued kernels (CUDA runs asynchronously), so that a stage's wall time holds its own
    work; nothing to wait for on the CPU."""
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)
