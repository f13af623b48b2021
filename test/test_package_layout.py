"""The package builds as ROS does it: `colcon build` installs what `ros2 run lpr_ros ...` looks up."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NETWORKS = ("fgf_net", "mmdf", "gcp_net", "ptnet_plt", "mpoe_net")  # each ships a checkpoint


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True)
    return [line for line in out.stdout.splitlines() if line and (REPO / line).is_file()]


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    if shutil.which("colcon") is None:
        pytest.skip("colcon is not installed (Debian: apt-get install colcon python3-colcon-ros)")
    workspace = tmp_path_factory.mktemp("ws")
    source = workspace / "src" / "lpr_ros"
    for name in tracked_files():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, source / name)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON"))}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    result = subprocess.run(["colcon", "build", "--event-handlers", "console_direct-"], cwd=workspace, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / "install" / "lpr_ros"


def test_package_xml_is_format_3_with_the_ros_dependencies():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "lpr_ros"
    deps = {e.text for e in root.iter() if e.tag.endswith("depend")}
    for dep in ("rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "nav_msgs", "visualization_msgs", "diagnostic_msgs"):
        assert dep in deps
    assert root.find("export/build_type").text == "ament_python"


def test_colcon_installs_the_executables_config_launch_and_ament_index_entry(colcon_install):
    for path in ("lib/lpr_ros/loop_closure_node", "lib/lpr_ros/loop_closure_lifecycle_node", "lib/lpr_ros/lpr",
                 "share/lpr_ros/config/fastdds_large_data.xml", "share/lpr_ros/config/lpr_ros.rviz",
                 "share/lpr_ros/config/train/fgf_net.yaml", "share/lpr_ros/package.xml",
                 "share/lpr_ros/config/scan_context.yaml", "share/lpr_ros/launch/loop_closure.launch.py",
                 *(f"share/lpr_ros/checkpoints/{m}.pt{ext}" for m in NETWORKS for ext in ("", ".json")),
                 "share/ament_index/resource_index/packages/lpr_ros"):
        assert (colcon_install / path).is_file(), f"{path} missing from the colcon install"
    assert os.access(colcon_install / "lib/lpr_ros/loop_closure_node", os.X_OK)


def test_installed_lpr_runs_and_finds_its_config_through_the_ament_index(colcon_install, tmp_path):
    site = next((colcon_install / "lib").glob("python3*/site-packages"))
    env = {**os.environ, "PYTHONPATH": str(site), "AMENT_PREFIX_PATH": str(colcon_install)}
    code = ("import lpr_core.config as c, lpr_core.resources as r; print(c.__file__); print(c.config_dir()); "
            "print(r.shipped_checkpoint('fgf_net'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    module_file, config, checkpoint = out.stdout.split()
    assert module_file.startswith(str(site))  # the installed copy, not the source tree
    assert Path(config) == colcon_install / "share" / "lpr_ros" / "config"
    assert Path(checkpoint) == colcon_install / "share" / "lpr_ros" / "checkpoints" / "fgf_net.pt"  # what checkpoint:="" loads
    help_text = subprocess.run([sys.executable, str(colcon_install / "lib/lpr_ros/lpr"), "--help"], cwd=tmp_path, env=env,
                               capture_output=True, text=True, check=True).stdout
    assert "replay" in help_text and "sim" in help_text
