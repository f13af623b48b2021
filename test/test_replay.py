"""`lpr replay` on real rosbags bags, against ground truth and against the live node fed the same bag."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lpr_core.evaluation import score_candidates
from lpr_core.geometry import read_tum, write_tum
from lpr_core.sim import SIM_PROTOCOL, SimConfig, simulate_drive
from lpr_ros.bags import write_drive_bag
from lpr_ros.replay import CSV_HEADER, read_candidates_csv

LPR = [str(Path(sys.executable).parent / "lpr")]
WINDOW = f"exclusion_window_s={SIM_PROTOCOL.exclusion_window_s}"  # the simulated drive lasts 26 s
ALL_LOOPS = "max_loop_rate_hz=0"  # every verified loop, not LIO-SAM's one a second


def lpr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*LPR, *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory) -> Path:
    """A simulated VLP-16 drive around a block and back to its start: bag (sqlite3) + poses.tum."""
    out = tmp_path_factory.mktemp("drive")
    drive = simulate_drive(SimConfig(seed=1, scans=260, sensor="vlp16", camera=False, trajectory="loop"))
    assert drive.revisits().sum() > 40
    write_drive_bag(drive, out / "bag", storage="sqlite3")
    write_tum(out / "poses.tum", drive.stamps_ns, drive.gt_poses)
    return out


def scores_of(rows, drive_dir: Path, keyframe_stamps_ns: np.ndarray):
    stamps, poses = read_tum(drive_dir / "poses.tum")
    pairs = np.array([(round(q * 1e9), round(m * 1e9)) for q, m, *_ in rows], dtype=np.int64)
    return score_candidates(pairs, keyframe_stamps_ns, stamps, poses[:, :3, 3], SIM_PROTOCOL)


def test_replay_reports_the_drives_revisits_with_high_precision(drive_dir, tmp_path):
    out = tmp_path / "loops.csv"
    result = lpr("replay", str(drive_dir / "bag"), "-p", WINDOW, "-p", ALL_LOOPS, "-p", "keyframe_distance_m=0",
                 "--out", str(out), "--ground-truth", str(drive_dir / "poses.tum"), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "260 scans, 260 keyframes" in result.stdout and "malformed messages skipped: 0" in result.stdout
    assert "scans/s" in result.stdout and "precision" in result.stdout
    assert out.read_text().splitlines()[0] == CSV_HEADER
    rows = read_candidates_csv(out, accepted_only=True)
    stamps, _ = read_tum(drive_dir / "poses.tum")
    scores = scores_of(rows, drive_dir, stamps)
    assert scores.false_positives == 0 and scores.true_positives >= 20, scores.text()
    assert scores.recall > 0.25, scores.text()  # VLP-16's 16 beams give sparse descriptors: fewer loops, all real
    for q, m, _, _, distance in rows:
        assert q - m > SIM_PROTOCOL.exclusion_window_s and 0 <= distance < 0.2  # candidate_threshold: ICP decides


def test_the_live_node_reports_what_replay_reports(drive_dir, ros_domain, tmp_path):
    from lpr_ros.live import NodeProcess, RosClient
    from lpr_ros.player import play_bag

    replayed = lpr("replay", str(drive_dir / "bag"), "-p", WINDOW, "--out", str(tmp_path / "replay.csv"), "--no-progress")
    assert replayed.returncode == 0, replayed.stderr
    # equality, not speed: no scan or odometry is dropped (reliable, deep reader histories, a long queue), and a scan
    # waits long enough for the odometry past its sweep that a loaded machine does not change its pose (1 s once
    # fell short in CI: one scan more than the last went without it; only the last scan waits the full 5 s)
    lossless = [f"qos_overrides./{topic}.subscription.{policy}" for topic in ("points", "odom")
                for policy in ("reliability:=reliable", "depth:=500")]
    node = NodeProcess(["-p", "exclusion_window_s:=10.0", "-p", "queue_size:=300", "-p", "sync_wait_s:=5.0",
                        *[arg for override in lossless for arg in ("-p", override)]], tmp_path / "node.log")
    client = RosClient()
    try:
        assert client.wait_for_subscriber(), node.output()
        play_bag(client.node, drive_dir / "bag", rate=2.0, topics=["/points", "/odom"])
        diag = client.wait_until(lambda d: d["scans_processed"] == "260", timeout=180)
        assert diag["scans_dropped_queue_full"] == "0", diag
        # only the last scan has no odometry after its sweep, in the bag as here
        assert diag["odometry_received"] == "260" and diag["scans_odometry_late"] == "1", diag
        time.sleep(0.5)
        edges = client.loop_edges()
        assert len(client.loop_rows()) == len(edges) and all(len(r) == 2 for r in client.loop_rows())
    finally:
        client.close()
        assert node.stop() == 0
    live = [(e.query_stamp, e.match_stamp, e.query_id, e.match_id, e.distance) for e in edges]
    replay = read_candidates_csv(tmp_path / "replay.csv", accepted_only=True)
    assert len(live) == len(replay) > 0
    np.testing.assert_allclose(np.array(live), np.array(replay), rtol=0, atol=1e-6)
    stamps, _ = read_tum(drive_dir / "poses.tum")
    live_scores = scores_of(live, drive_dir, stamps)  # what the node published, against the ground truth
    assert live_scores.false_positives == 0 and live_scores.true_positives == len(live), live_scores.text()


def test_an_mcap_bag_gives_the_same_candidates(drive_dir, tmp_path):
    drive = simulate_drive(SimConfig(seed=1, scans=260, sensor="vlp16", camera=False, trajectory="loop"))
    write_drive_bag(drive, tmp_path / "bag_mcap", storage="mcap")
    assert any(p.suffix == ".mcap" for p in (tmp_path / "bag_mcap").iterdir())
    for name, bag in (("sqlite3", drive_dir / "bag"), ("mcap", tmp_path / "bag_mcap")):
        result = lpr("replay", str(bag), "-p", WINDOW, "--out", str(tmp_path / f"{name}.csv"), "--no-progress")
        assert result.returncode == 0, result.stderr
    assert read_candidates_csv(tmp_path / "sqlite3.csv") == read_candidates_csv(tmp_path / "mcap.csv")


def write_bag(path: Path, messages: list[tuple[str, object | bytes]]) -> None:
    """A bag of PointCloud2 messages (rosbags objects, or raw CDR bytes) on the given topics."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=8) as writer:
        connections = {}
        for i, (topic, msg) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=typestore)
            raw = msg if isinstance(msg, bytes) else typestore.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
            writer.write(connections[topic], (i + 1) * 100_000_000, raw)


def kitti_clouds(real_data) -> list[object]:
    from lpr_core.io.readers import read_kitti_bin
    from lpr_core.scan import Scan
    from msg_adapters.kit import rosbags_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    files = sorted((real_data / "kitti_odometry/sequences/00/velodyne").glob("00000[0-8].bin"))  # frames 0, 2, .. 8
    clouds = []
    for lap in range(2):
        for i, f in enumerate(files):
            scan = read_kitti_bin(f)
            clouds.append(scan_to_pointcloud2(Scan(scan.points, stamp_ns=(lap * 60 + i) * 1_000_000_000,
                                                   intensity=scan.intensity), rosbags_kit()))
    return clouds


def test_malformed_messages_in_a_bag_are_skipped_with_their_reasons(real_data, tmp_path):
    from dataclasses import replace

    clouds = kitti_clouds(real_data)
    short = replace(clouds[0], data=clouds[0].data[:1000])
    no_xyz = replace(clouds[0], fields=[replace(f, name=f"f{i}") for i, f in enumerate(clouds[0].fields)])
    messages = [("/velodyne_points", m) for m in clouds[:5]]
    messages += [("/velodyne_points", short), ("/velodyne_points", no_xyz), ("/velodyne_points", b"\x00\x01\x00\x00garbage")]
    messages += [("/velodyne_points", m) for m in clouds[5:]]
    write_bag(tmp_path / "bag", messages)
    out = tmp_path / "loops.csv"
    result = lpr("replay", str(tmp_path / "bag"), "-p", ALL_LOOPS, "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "13 scans, 10 keyframes" in result.stdout and "malformed messages skipped: 3" in result.stdout
    assert "fewer than" in result.stdout and "no x/y/z field" in result.stdout and "undecodable CDR" in result.stdout
    rows = read_candidates_csv(out, accepted_only=True)
    assert [(r[2], r[3]) for r in rows] == [(5 + i, i) for i in range(5)]  # the second lap matches the first


def test_the_pointcloud2_topic_is_found_by_type_or_chosen(real_data, tmp_path):
    clouds = kitti_clouds(real_data)
    write_bag(tmp_path / "one", [("/lidar/points", m) for m in clouds])
    assert lpr("replay", str(tmp_path / "one"), "--no-progress").returncode == 0
    write_bag(tmp_path / "two", [("/front/points", m) for m in clouds] + [("/rear/points", clouds[0])])
    ambiguous = lpr("replay", str(tmp_path / "two"), "--no-progress")
    assert ambiguous.returncode == 2
    assert "several PointCloud2 topics" in ambiguous.stderr and "--topic" in ambiguous.stderr
    chosen = lpr("replay", str(tmp_path / "two"), "--topic", "/front/points", "--no-progress")
    assert chosen.returncode == 0 and "/front/points" in chosen.stdout
    missing = lpr("replay", str(tmp_path / "two"), "--topic", "/nope", "--no-progress")
    assert missing.returncode == 2 and "no topic /nope" in missing.stderr
    assert lpr("replay", str(tmp_path / "absent"), "--no-progress").returncode == 2


def test_descriptors_of_kitti_files_and_a_bag(real_data, tmp_path):
    folder = real_data / "kitti_odometry/sequences/02/velodyne"
    out = tmp_path / "d.npy"
    result = lpr("descriptors", str(folder), "--model", "scan_context", "--out", str(out))
    assert result.returncode == 0, result.stderr
    descriptors = np.load(out)
    meta = json.loads(Path(str(out) + ".json").read_text())
    files = sorted(str(p) for p in folder.glob("*.bin"))
    assert descriptors.shape == (len(files), 1200) and descriptors.dtype == np.float32
    assert meta["rows"] == files and meta["model"] == "scan_context"
    write_bag(tmp_path / "bag", [("/points", m) for m in kitti_clouds(real_data)[:3]])
    result = lpr("descriptors", str(tmp_path / "bag"), "--model", "scan_context", "--out", str(tmp_path / "b.npy"))
    assert result.returncode == 0, result.stderr
    from_bag = np.load(tmp_path / "b.npy")
    first_files = np.load(out)  # sequence 02, not 00: the bag's rows must differ from these
    assert from_bag.shape == (3, 1200) and not np.allclose(from_bag[0], first_files[0])
