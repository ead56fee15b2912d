"""The models shipped inside the package, by name, and ``hd2reg.checkpoint`` -> the file it means.

``hd2reg.checkpoint`` is either a path to a checkpoint file or the name of a packaged model; empty means the
default one. Each packaged model has its card beside it (``<file>.json``: training command, data, measured
figures); docs/MODELS.md says which to use for which sensor.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"

# name -> file under hd2reg_ros/weights/
PACKAGED_MODELS: dict[str, str] = {
    "lidar": "hd2reg_lidar.pt",
    "lidar_v2": "hd2reg_lidar_v2.pt",
}
DEFAULT_MODEL = "lidar"


def packaged_model_path(name: str) -> Path:
    """The file of a packaged model (``KeyError`` naming the choices for an unknown name)."""
    if name not in PACKAGED_MODELS:
        raise KeyError(f"no packaged model {name!r}; packaged: {', '.join(sorted(PACKAGED_MODELS))}")
    return WEIGHTS_DIR / PACKAGED_MODELS[name]


def resolve_checkpoint(value: str) -> Path:
    """``hd2reg.checkpoint`` -> a path: '' = the default packaged model, a packaged name = its file, else the
    value as a path (whether it exists is the caller's check: ``registrar_config_problem`` / ``load_checkpoint``)."""
    name = value or DEFAULT_MODEL
    return packaged_model_path(name) if name in PACKAGED_MODELS else Path(value)
