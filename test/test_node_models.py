"""The node with a learned model over real DDS, fed a simulated bag (with camera images for MMDF): it runs,
publishes, and `lpr replay` of the same bag gives the same loops. Weights are untrained ones saved by the test
(the descriptors are random projections, which is enough to check the plumbing end to end)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from lpr_core.config import load_detector_config, read_params_file
from lpr_core.models import load_model
from lpr_core.sim import SimConfig, simulate_drive
from lpr_ros.replay import read_candidates_csv

LPR = str(Path(sys.executable).parent / "lpr")
WINDOW = 10.0


@pytest.fixture(scope="module")
def camera_drive(tmp_path_factory) -> Path:
    """A short simulated VLP-16 drive with camera images around a block and back: bag + poses.tum + params.yaml."""
    from lpr_ros.commands.sim import simulate

    out = tmp_path_factory.mktemp("camera_drive")
    simulate(SimConfig(seed=3, scans=140, sensor="vlp16", camera=True, trajectory="loop", scan_spacing_m=2.0), out)
    assert (out / "params.yaml").is_file()
    return out


def untrained_checkpoint(model: str, folder: Path, extra: dict) -> Path:
    """Untrained weights saved as a checkpoint file, as `lpr train` would save trained ones: a threshold for one view
    and for two (what yaw_views 0 may choose)."""
    config = load_detector_config(model=model, overrides={"checkpoint": "none", "distance_threshold": 1.0,
                                                          "yaw_views": 1, **extra})
    network = load_model(config, warn=lambda text: None)
    path = folder / f"{model}.pt"
    network.save_checkpoint(path, {"distance_threshold": 0.5, "distance_thresholds": {"2": 0.5}})
    return path


@pytest.mark.parametrize("model", ["fgf_net", "mmdf"])
def test_the_node_runs_a_learned_model_and_equals_replay(model, camera_drive, ros_domain, tmp_path):
    import subprocess

    from lpr_ros.live import NodeProcess, RosClient
    from lpr_ros.player import play_bag

    params = read_params_file(camera_drive / "params.yaml")
    extra = {"camera_extrinsic": params["camera_extrinsic"]} if model == "mmdf" else {}
    checkpoint = untrained_checkpoint(model, tmp_path, extra)
    settings = ["exclusion_window_s=10.0", "max_loop_rate_hz=0", f"checkpoint={checkpoint}"]
    replayed = subprocess.run([LPR, "replay", str(camera_drive / "bag"), "--model", model, "--params",
                               str(camera_drive / "params.yaml"), *(a for s in settings for a in ("-p", s)),
                               "--out", str(tmp_path / "replay.csv"), "--no-progress"],
                              capture_output=True, text=True, timeout=900)
    assert replayed.returncode == 0, replayed.stderr
    assert "140 scans" in replayed.stdout and "scans rejected: 0" in replayed.stdout, replayed.stdout
    topics = ("points", "odom", "image", "camera_info")  # equality, not transport: DDS may lose nothing, so reliable
    reliable = [f"qos_overrides./{t}.subscription.{policy}" for t in topics  # and deep enough for a GIL-bound model
                for policy in ("reliability:=reliable", "depth:=200")]
    node = NodeProcess(["--params-file", str(camera_drive / "params.yaml"), "-p", f"model:={model}",
                        *(a for s in settings for a in ("-p", s.replace("=", ":=", 1))),
                        *(a for r in reliable for a in ("-p", r)), "-p", "queue_size:=300"], tmp_path / "node.log")
    client = RosClient()
    try:
        assert client.wait_for_subscriber(60), node.output()
        assert node.wait_for_output("listening on"), node.output()
        if model == "mmdf":
            assert "camera on /image" in node.output()
        play_bag(client.node, camera_drive / "bag", rate=0.5 if model == "mmdf" else 1.0)
        diag = client.wait_until(lambda d: d["scans_processed"] == "140", timeout=300)
        assert diag["scans_processed"] == "140" and diag["scans_without_image"] == "0", (diag, node.output())
        live_edges = client.wait_for_loops(len(read_candidates_csv(tmp_path / "replay.csv", accepted_only=True)))
    finally:
        client.close()
        assert node.stop() == 0, node.output()
    live = [(e.query_stamp, e.match_stamp, e.query_id, e.match_id, e.distance) for e in live_edges]
    replay = read_candidates_csv(tmp_path / "replay.csv", accepted_only=True)
    assert len(live) == len(replay)
    if replay:
        np.testing.assert_allclose(np.array(live), np.array(replay), rtol=0, atol=1e-5)
    assert int(diag["keyframes"]) > 20


def test_a_camera_model_skips_scans_without_an_image_and_says_so(camera_drive, tmp_path):
    import subprocess

    params = read_params_file(camera_drive / "params.yaml")
    checkpoint = untrained_checkpoint("mmdf", tmp_path, {"camera_extrinsic": params["camera_extrinsic"]})
    no_images = tmp_path / "no_images"
    copy_bag(camera_drive / "bag", no_images, keep=("/points", "/odom", "/camera_info"))
    result = subprocess.run([LPR, "replay", str(no_images), "--model", "mmdf", "--params", str(camera_drive / "params.yaml"),
                             "-p", f"checkpoint={checkpoint}", "--no-progress"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "140 x no camera image" in result.stdout, result.stdout


def copy_bag(source: Path, target: Path, keep: tuple[str, ...]) -> None:
    """A copy of a bag with only the `keep` topics (raw CDR copied as is)."""
    from rosbags.rosbag2 import Writer

    from lpr_core.io.bags import open_bag

    with open_bag(source) as reader, Writer(target, version=8) as writer:
        connections = {c.topic: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest)
                       for c in reader.connections if c.topic in keep}
        for connection, timestamp, raw in reader.messages(connections=[c for c in reader.connections if c.topic in keep]):
            writer.write(connections[connection.topic], timestamp, raw)


def test_sim_params_give_the_camera_pose_the_scans_carry(camera_drive):
    from lpr_core.geometry import invert_pose, parse_extrinsic

    params = read_params_file(camera_drive / "params.yaml")
    drive = simulate_drive(SimConfig(seed=3, scans=2, sensor="vlp16", camera=True, trajectory="loop", scan_spacing_m=2.0))
    T_cam_lidar = drive.frame(0).scan.camera.T_cam_lidar
    np.testing.assert_allclose(invert_pose(parse_extrinsic(params["camera_extrinsic"])), T_cam_lidar, atol=1e-6)
