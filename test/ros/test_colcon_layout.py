"""`colcon build` of this repository yields the ROS 2 install layout users rely on (ros2 run / ros2 launch)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def colcon() -> str:
    exe = Path(sys.executable).parent / "colcon"
    found = str(exe) if exe.exists() else shutil.which("colcon")
    if not found:
        pytest.skip("colcon is not installed (requirements.txt installs it)")
    return found


def test_colcon_build_installs_executable_and_share_files(tmp_path):
    src = tmp_path / "ws" / "src" / "hd2reg_ros"
    src.parent.mkdir(parents=True)
    src.symlink_to(REPO, target_is_directory=True)
    ws = tmp_path / "ws"
    out = subprocess.run([colcon(), "build", "--base-paths", "src", "--build-base", "build", "--install-base",
                          "install"], cwd=ws, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    inst = ws / "install" / "hd2reg_ros"
    assert (inst / "lib" / "hd2reg_ros" / "register_node").exists()
    assert (inst / "lib" / "hd2reg_ros" / "hd2reg").exists()
    share = inst / "share" / "hd2reg_ros"
    assert (share / "package.xml").exists()
    assert (share / "config" / "register_node.yaml").exists()
    assert (share / "launch" / "register.launch.py").exists()
    assert (inst / "share" / "ament_index" / "resource_index" / "packages" / "hd2reg_ros").exists()
