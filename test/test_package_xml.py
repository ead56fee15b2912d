"""package.xml declares what the code imports, so `rosdep install --from-paths` on a ROS machine pulls it."""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Top-level import name -> the package.xml dependency that provides it. An import missing here fails the test:
# decide its key (a ROS package, a rosdep key, or NO_KEY with the reason) when adding a dependency.
NO_KEY = "pip only (requirements.txt)"
PROVIDERS = {
    "rclpy": "rclpy", "rcl_interfaces": "rcl_interfaces", "builtin_interfaces": "builtin_interfaces",
    "sensor_msgs": "sensor_msgs", "geometry_msgs": "geometry_msgs", "nav_msgs": "nav_msgs", "std_msgs": "std_msgs",
    "std_srvs": "std_srvs", "diagnostic_msgs": "diagnostic_msgs", "tf2_msgs": "tf2_msgs", "launch": "launch",
    "launch_ros": "launch_ros", "ament_index_python": "ament_index_python",
    "numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml", "pydantic": "python3-pydantic",
    "tqdm": "python3-tqdm", "matplotlib": "python3-matplotlib", "torch": "python3-torch",
    "open3d": "python3-open3d-pip", "rosbags": "python3-rosbags-pip", "threadpoolctl": "python3-threadpoolctl",
    "small_gicp": NO_KEY,  # no rosdep key exists
    "kiss_icp": NO_KEY,  # no rosdep key exists (the tracked odometry's map and ICP)
}


def _declared() -> set[str]:
    root = ET.parse(ROOT / "package.xml").getroot()
    return {e.text.strip() for e in root if e.tag in ("depend", "exec_depend") and e.text}


def _third_party_imports() -> dict[str, str]:
    """{top-level module: first file importing it} over the package and the launch files."""
    stdlib = set(sys.stdlib_module_names)
    found: dict[str, str] = {}
    for path in sorted([*(ROOT / "hd2reg_ros").rglob("*.py"), *(ROOT / "launch").glob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in stdlib and top != "hd2reg_ros" and top != "__future__":
                    found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def test_every_import_has_a_declared_provider():
    declared = _declared()
    missing = []
    for module, where in sorted(_third_party_imports().items()):
        provider = PROVIDERS.get(module)
        if provider is None:
            missing.append(f"{module} (imported in {where}) has no entry in PROVIDERS")
        elif provider != NO_KEY and provider not in declared:
            missing.append(f"{module} (imported in {where}) needs <exec_depend>{provider}</exec_depend>")
    assert not missing, "\n".join(missing)


def test_launch_dependencies_are_declared():
    # The launch file imports launch_ros and ament_index_python; neither had been declared.
    assert {"launch", "launch_ros", "ament_index_python"} <= _declared()
