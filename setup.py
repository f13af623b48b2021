"""ament_python set-up: `colcon build` on a ROS 2 install, `pip install -e .` in the project's venv."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lpr_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[f"{p}*" for p in ("lpr_core", "msg_adapters", "lpr_ros")]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.rviz")),
        (f"share/{PACKAGE}/config/train", glob("config/train/*.yaml")),
        (f"share/{PACKAGE}/checkpoints", glob("checkpoints/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="lpr_ros maintainers",
    maintainer_email="lpr_ros@example.org",
    description="LiDAR place recognition and loop-closure detection for ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "loop_closure_node = lpr_ros.node:main",
            "loop_closure_lifecycle_node = lpr_ros.lifecycle_node:main",
            "lpr = lpr_ros.cli:main",
        ],
    },
)
