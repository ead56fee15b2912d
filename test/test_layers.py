"""The layer order of ``hd2reg_ros/__init__.py``, enforced by walking every import (module level and lazy ones
inside functions alike): a lower layer never imports a higher one, and nothing outside ``ros/`` (and the CLI's
lazy entry points into it) imports rclpy or ROS message packages."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hd2reg_ros"

# Which layers each layer may import (besides itself). The odometry never imports the network (model/).
ALLOWED: dict[str, set[str]] = {
    "config": set(),
    "geometry": set(),
    "data": {"config", "geometry"},
    "model": {"config", "geometry", "data"},
    "registration": {"config", "geometry", "data", "model"},
    "odometry": {"config", "geometry", "data", "registration"},
    "eval": {"config", "geometry", "data", "model", "registration", "odometry"},
    "train": {"config", "geometry", "data", "model", "registration", "odometry", "eval"},
    "ros": {"config", "geometry", "data", "registration", "odometry", "eval"},
    "cli": {"config", "geometry", "data", "model", "registration", "odometry", "eval", "train", "ros"},
}
ROS_MODULES = ("rclpy", "sensor_msgs", "geometry_msgs", "nav_msgs", "std_srvs", "tf2_msgs", "diagnostic_msgs",
               "rcl_interfaces", "builtin_interfaces", "std_msgs")


def _layer(module: str) -> str:
    """``hd2reg_ros.registration.fpfh`` -> ``registration``; ``hd2reg_ros.config`` -> ``config``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path, package: Path = PACKAGE) -> str:
    return ".".join(path.relative_to(package.parent).with_suffix("").parts)


def _imports(path: Path, package_dir: Path = PACKAGE) -> list[tuple[str, int, bool]]:
    """(absolute module, line, at module level) for every import in ``path``."""
    package = _module_name(path, package_dir).split(".")[:-1]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                names = [".".join(base + ([node.module] if node.module else []))]
                if not node.module:  # ``from .. import registration`` names modules
                    names = [f"{names[0]}.{a.name}" for a in node.names]
            else:
                names = [node.module or ""]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out.extend((name, node.lineno, id(node) in top_level) for name in names)
    return out


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_every_layer_is_known():
    layers = {_layer(_module_name(p)) for p in _modules()}
    assert layers - {"__init__"} <= set(ALLOWED), f"layers without a rule: {layers - set(ALLOWED)}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down(path: Path):
    assert not _violations(path)


def _violations(path: Path, package_dir: Path = PACKAGE) -> list[str]:
    own = _layer(_module_name(path, package_dir))
    if own == "__init__":
        return []
    bad = []
    for name, line, top in _imports(path, package_dir):
        root = name.split(".")[0]
        if root == "hd2reg_ros" and name != "hd2reg_ros":
            target = _layer(name)
            if target != own and target not in ALLOWED[own]:
                bad.append(f"line {line}: {own} imports {name}")
        elif root in ROS_MODULES and own != "ros" and not (own == "cli" and not top):
            bad.append(f"line {line}: {own} imports {name} (ROS is for ros/ only)")
    return bad


def test_the_walker_sees_lazy_imports(tmp_path):
    """The walker itself: imports inside a function are found and resolved like module-level ones."""
    package_dir = tmp_path / "hd2reg_ros"
    probe = package_dir / "geometry" / "probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text("from .se3 import invert\n\ndef f():\n    from ..train import trainer\n    import rclpy\n",
                     encoding="utf-8")
    found = {name for name, _, _ in _imports(probe, package_dir)}
    assert found == {"hd2reg_ros.geometry.se3", "hd2reg_ros.train", "rclpy"}
    bad = _violations(probe, package_dir)
    assert len(bad) == 2 and "geometry imports hd2reg_ros.train" in bad[0] and "rclpy" in bad[1]
