"""ament_python package that also installs with plain ``pip install -e .`` (how the tests run here)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hd2reg_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["weights/*.pt", "weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml") + glob("config/*.xml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="hd2reg_ros maintainers",
    maintainer_email="maintainers@hd2reg-ros.dev",
    description="HD2Reg learned LiDAR registration and odometry as a ROS 2 node",
    license="MIT",
    tests_require=["pytest"],
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "hd2reg = hd2reg_ros.cli:main",
            "register_node = hd2reg_ros.ros.register_node:main",
        ],
    },
)
