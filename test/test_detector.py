"""LoopClosureDetector on real scans: loops where the ground truth has them, none where it has none."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from lpr_core.config import load_detector_config
from lpr_core.detector import AUTO_VIEWS_REVIEW_KEYFRAMES, LoopClosureDetector
from lpr_core.errors import ConfigError
from lpr_core.geometry import azimuth_coverage_deg
from lpr_core.io.readers import read_kitti_bin, read_kitti_poses, read_pcd
from lpr_core.queueing import PoseBuffer
from lpr_core.scan import Scan

SECOND = 1_000_000_000
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def config(**overrides):
    """The default Scan Context configuration, every verified loop reported (scans here are 0.2 s apart)."""
    return load_detector_config(overrides={"max_loop_rate_hz": 0.0, **overrides})


def kitti_frames(real_data, sequence: str = "00") -> list[Scan]:
    files = sorted((real_data / f"kitti_odometry/sequences/{sequence}/velodyne").glob("00000[0-8].bin"))
    return [read_kitti_bin(f) for f in files]


def drive_twice(scans: list[Scan], gap_s: float) -> list[Scan]:
    """The same frames driven again gap_s later (stamps 0.2 s apart), as a revisit of the same street."""
    out = []
    for lap in range(2):
        for i, scan in enumerate(scans):
            stamp = 1_700_000_000 * SECOND + int((lap * gap_s + 0.2 * i) * SECOND)
            out.append(Scan(scan.points, stamp_ns=stamp, intensity=scan.intensity))
    return out


def test_a_revisit_matches_the_same_frames_of_the_first_lap(real_data):
    scans = kitti_frames(real_data)
    detector = LoopClosureDetector(config())
    found = []
    for scan in drive_twice(scans, gap_s=60.0):
        found += detector.process(scan).candidates
    n = len(scans)
    assert [(c.query_id, c.match_id) for c in found] == [(n + i, i) for i in range(n)]
    for c in found:
        assert c.distance == pytest.approx(0.0, abs=1e-6)
        assert c.yaw_rad == pytest.approx(0.0, abs=1e-9)
        assert c.query_stamp - c.match_stamp == pytest.approx(60.0)


def test_nothing_inside_the_exclusion_window_is_matched(real_data):
    """Message stamps, not wall time: the second lap only 20 s later is within the 30 s window."""
    detector = LoopClosureDetector(config())
    found = [c for scan in drive_twice(kitti_frames(real_data), gap_s=20.0) for c in detector.process(scan).candidates]
    assert found == []
    shorter = LoopClosureDetector(config(exclusion_window_s=10.0))
    found = [c for scan in drive_twice(kitti_frames(real_data), gap_s=20.0) for c in shorter.process(scan).candidates]
    assert len(found) == 5


def test_without_odometry_a_lone_loop_is_held_until_the_next_keyframe_agrees(real_data):
    """loop_consistency 2: a revisit gives loops from consecutive keyframes to neighbouring matches, and the second
    one publishes; a loop no neighbour agrees with stays unpublished, with its reason."""
    scans = kitti_frames(real_data)
    n = len(scans)
    detector = LoopClosureDetector(config(loop_consistency=2))
    results = [detector.process(scan) for scan in drive_twice(scans, gap_s=60.0)]
    revisit = results[n:]
    assert revisit[0].loops == [] and "loop_consistency" in revisit[0].candidates[0].reason
    assert np.isfinite(revisit[0].candidates[0].fitness)  # verified by ICP, then held
    assert [(c.query_id, c.match_id) for r in revisit[1:] for c in r.loops] == [(n + i, i) for i in range(1, n)]
    # one keyframe back at an old place, then somewhere else: held, never published
    lone = LoopClosureDetector(config(loop_consistency=2))
    for i, scan in enumerate(scans):
        lone.process(Scan(scan.points, stamp_ns=i * SECOND))
    back = lone.process(Scan(scans[3].points, stamp_ns=100 * SECOND))
    assert back.loops == [] and back.candidates and "loop_consistency" in back.candidates[0].reason
    # with odometry the drift check vets each loop: the same lone revisit is published at once
    odometry = PoseBuffer(max_gap_ns=0)
    vetted = LoopClosureDetector(config(loop_consistency=2))
    for i, scan in enumerate([*scans, scans[3]]):
        pose = np.eye(4)
        pose[0, 3] = 3.0 * (i if i < n else 3)
        stamp = (i if i < n else 100) * SECOND
        odometry.add(stamp, pose)
        result = vetted.process(Scan(scan.points, stamp_ns=stamp), odometry)
    assert [(c.query_id, c.match_id) for c in result.loops] == [(n, 3)]


def test_a_turned_revisit_reports_the_yaw_and_verification_the_relative_pose(real_data):
    scans = kitti_frames(real_data)
    detector = LoopClosureDetector(config(novelty_threshold=0.0))  # the same place twice in a row
    detector.process(Scan(scans[4].points, stamp_ns=0))
    yaw = np.radians(90.0)
    c, s = np.cos(-yaw), np.sin(-yaw)  # the sensor turned +90 deg: points turn -90 deg in its frame
    turned = scans[4].points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32).T
    result = detector.process(Scan(turned.astype(np.float32), stamp_ns=100 * SECOND))
    assert len(result.candidates) == 1 and result.loops == result.candidates
    loop = result.loops[0]
    assert np.degrees(loop.yaw_rad) == pytest.approx(90.0, abs=1e-6)
    # the query keyframe's LiDAR pose in the match's frame: turned +90 deg about z, not moved
    assert np.degrees(np.arctan2(loop.T_match_query[1, 0], loop.T_match_query[0, 0])) == pytest.approx(90.0, abs=0.5)
    assert np.linalg.norm(loop.T_match_query[:3, 3]) < 0.1


def test_different_drives_never_close_a_loop(real_data):
    """KITTI 00, 02, 05, 06 and 08 are different places: played one after another, no candidate is reported."""
    detector = LoopClosureDetector(config(exclusion_window_s=0.0))
    stamp = 0
    reported = []
    for sequence in ("00", "02", "05", "06", "08"):
        for scan in kitti_frames(real_data, sequence):
            stamp += 100 * SECOND
            result = detector.process(Scan(scan.points, stamp_ns=stamp))
            reported += [(sequence, c) for c in result.candidates]
    # frames of one sequence are within ~10 m of each other: a match may only ever be within the same drive
    assert all(c.match_id // 5 == c.query_id // 5 for _, c in reported)


def test_mulran_keyframes_without_revisits_give_no_loop_closures(real_data):
    root = real_data / "mulran_kaist03"
    stamps = np.loadtxt(root / "times.txt")[:21]
    detector = LoopClosureDetector(config())
    found = []
    for i, path in enumerate(sorted((root / "Scans").glob("*.pcd"))):
        scan = read_pcd(path)
        scan.stamp_ns = round(stamps[i] * 1e9)
        found += detector.process(scan).candidates
    assert found == []


def test_kitti_ground_truth_agrees_with_a_short_window_match(real_data):
    """With the window shrunk to 0.5 s and a looser threshold, frames 0-8 of KITTI 00 (~1.5 m apart) match each
    other; every match is a nearby frame."""
    poses = read_kitti_poses(real_data / "kitti_odometry/sequences/00/poses.txt")
    files = sorted((real_data / "kitti_odometry/sequences/00/velodyne").glob("00000[0-8].bin"))
    frame_of = {}
    detector = LoopClosureDetector(config(exclusion_window_s=0.5, distance_threshold=0.2))
    found = []
    for path in files:
        index = int(path.stem)
        scan = read_kitti_bin(path)
        scan.stamp_ns = index * SECOND
        frame_of[scan.stamp_ns] = index
        found += detector.process(scan).candidates
    assert len(found) >= 4, "neighbouring frames ~1.5 m apart should fall under a 0.2 threshold"
    for c in found:
        gap = np.linalg.norm(poses[frame_of[c.query_stamp_ns], :3, 3] - poses[frame_of[c.match_stamp_ns], :3, 3])
        assert gap < 3.0


def test_empty_and_invalid_scans_are_rejected_with_the_reason():
    detector = LoopClosureDetector(config())
    result = detector.process(Scan(np.zeros((0, 3), np.float32), stamp_ns=1, dropped_invalid=500))
    assert result.keyframe_id is None and "0 valid points" in result.rejected
    assert len(detector.database) == 0


def test_keyframe_policy_every_nth_scan_and_by_odometry_distance(real_data):
    scan = kitti_frames(real_data)[0]
    every_third = LoopClosureDetector(config(keyframe_every_n=3, novelty_threshold=0.0))
    ids = [every_third.process(Scan(scan.points, stamp_ns=i)).keyframe_id for i in range(7)]
    assert ids == [0, None, None, 1, None, None, 2]

    by_distance = LoopClosureDetector(config(keyframe_distance_m=2.0))
    odometry = PoseBuffer()
    ids = []
    for i, x in enumerate([0.0, 0.5, 1.0, 2.1, 2.5, 4.0, 4.2]):
        pose = np.eye(4)
        pose[0, 3] = x
        odometry.add(i * SECOND, pose)
        ids.append(by_distance.process(Scan(scan.points, stamp_ns=i * SECOND), odometry).keyframe_id)
    assert ids == [0, None, None, 1, None, None, 2]
    stored = by_distance.pose_of(1)
    assert stored is not None and stored[0, 3] == pytest.approx(2.1)


def test_saved_database_lets_a_later_session_match_at_once(real_data, tmp_path):
    scans = kitti_frames(real_data)
    path = tmp_path / "keyframes.lprdb"
    settings = config(database_path=str(path))
    first, note = LoopClosureDetector.open(settings)
    assert note is None and len(first.database) == 0
    for i, scan in enumerate(scans):
        first.process(Scan(scan.points, stamp_ns=i * SECOND))
    first.save()
    # restarted a second after the save: the first session's last keyframes are inside the window, no loop
    restarted, _ = LoopClosureDetector.open(settings)
    assert restarted.process(Scan(scans[-1].points, stamp_ns=len(scans) * SECOND)).candidates == []
    # a later session (a new recording) matches the first session's keyframes at once
    second, _ = LoopClosureDetector.open(settings)
    result = second.process(Scan(scans[2].points, stamp_ns=1000 * SECOND))
    assert [(c.query_id, c.match_id) for c in result.loops] == [(len(scans), 2)]
    assert result.loops[0].match_session < result.loops[0].query_session


def test_odometry_refuses_a_look_alike_place_far_from_where_it_says_we_are(real_data):
    """The same scan seen twice is a perfect descriptor and ICP match. Odometry that puts the two keyframes 60 m
    apart (5 % drift of 60 m driven plus 5 m allows 8 m) refuses it before ICP; 2 m apart, it is accepted."""
    scan = kitti_frames(real_data)[0]
    for offset_m, accepted in ((60.0, False), (2.0, True)):
        detector = LoopClosureDetector(config())
        odometry = PoseBuffer()
        for k, x in enumerate((0.0, offset_m)):
            pose = np.eye(4)
            pose[0, 3] = x
            odometry.add(k * 40 * SECOND, pose)
            result = detector.process(Scan(scan.points, stamp_ns=k * 40 * SECOND), odometry)
        assert len(result.candidates) == 1 and bool(result.loops) == accepted, result.candidates
        if not accepted:
            assert "odometry puts the keyframes 60.0 m apart" in result.candidates[0].reason


def test_yaw_views_on_a_narrow_field_of_view_sensor_warns_once_and_names_the_fix(real_data):
    livox = np.load(real_data / "sequences/hku_mb.npz")
    narrow = [Scan(livox[f"xyz_{i:06d}"].astype(np.float32), stamp_ns=(i + 1) * SECOND) for i in range(2)]
    at128 = read_pcd(real_data / "sensors/hesai_at128.pcd")
    spinning = kitti_frames(real_data)[0]
    assert azimuth_coverage_deg(narrow[0].points) < 90 and 90 < azimuth_coverage_deg(at128.points) < 180
    assert azimuth_coverage_deg(spinning.points) > 300

    def warnings(scans: list[Scan], views: int) -> list[str]:
        said: list[str] = []
        detector = LoopClosureDetector(load_detector_config(None, "fgf_net", {
            "checkpoint": "none", "distance_threshold": 0.5, "yaw_views": views, "num_threads": 1}), warn=said.append)
        for scan in scans:
            assert detector.process(scan).keyframe_id is not None
        return [text for text in said if "degrees of azimuth" in text]

    said = warnings(narrow, 2)
    assert len(said) == 1 and "yaw_views 2" in said[0] and "set yaw_views: 1" in said[0]  # once, not per scan
    assert len(warnings([at128], 2)) == 1
    assert warnings(narrow, 1) == [] and warnings([spinning], 2) == [] and warnings(narrow, 0) == []


def _auto_detector(tmp_path, **overrides) -> tuple[LoopClosureDetector, list[str]]:
    """The shipped FGF-Net at its default yaw_views (0: chosen by the field of view), what it logged at info."""
    said: list[str] = []
    settings = load_detector_config(None, "fgf_net", {"num_threads": 1, "database_path": str(tmp_path / "db"),
                                                      **overrides})
    detector, _ = LoopClosureDetector.open(settings, warn=lambda text: None, inform=said.append)
    return detector, said


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_yaw_views_0_chooses_by_the_field_of_view_at_the_first_keyframe_with_that_counts_threshold(real_data, tmp_path):
    sidecar = json.loads((CHECKPOINTS / "fgf_net.pt.json").read_text())
    thresholds = {int(sidecar.get("yaw_views", 1)): sidecar["distance_threshold"],
                  **{int(k): v for k, v in sidecar["distance_thresholds"].items()}}
    livox = np.load(real_data / "sequences/hku_mb.npz")
    narrow = [Scan(livox[f"xyz_{i:06d}"].astype(np.float32), stamp_ns=(i + 1) * SECOND) for i in range(3)]
    spinning = kitti_frames(real_data)[:3]
    for scans, views in ((narrow, 1), (spinning, 2)):
        detector, said = _auto_detector(tmp_path / f"{views}")
        assert load_detector_config(None, "fgf_net").yaw_views == 0 and detector.views_pending
        for scan in scans:
            assert detector.process(scan).keyframe_id is not None
        assert detector.model.yaw_views == views and detector.threshold == pytest.approx(thresholds[views])
        assert len(said) == 1 and f"yaw_views 0 (auto) chose {views}" in said[0], said  # once, not per scan
        # the same descriptors and database as a node set to that count
        fixed = LoopClosureDetector(load_detector_config(None, "fgf_net", {"num_threads": 1, "yaw_views": views}))
        assert fixed.schema() == detector.schema() == detector.database.schema
        prepared = fixed.model.prepare(scans[-1])
        stored = detector.database.descriptor(len(detector.database) - 1)
        assert np.allclose(fixed.model.describe([prepared])[0], stored, atol=1e-5)


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_yaw_views_0_continues_a_saved_database_with_the_count_its_keyframes_were_described_with(real_data, tmp_path):
    from lpr_core.database import SchemaMismatchError

    first, _ = _auto_detector(tmp_path)
    for scan in kitti_frames(real_data)[:2]:
        first.process(scan)
    first.save()
    again, said = _auto_detector(tmp_path)  # before any scan: the saved keyframes say 2 views
    assert not again.views_pending and again.model.yaw_views == 2 and len(again.database) == 2
    assert len(said) == 1 and "chose 2: the keyframes in" in said[0]
    livox = np.load(real_data / "sequences/hku_mb.npz")
    again.process(Scan(livox["xyz_000000"].astype(np.float32), stamp_ns=first.database.keyframe(1).stamp_ns + 60 * SECOND))
    assert again.model.yaw_views == 2 and len(said) == 1  # a narrow scan later does not change what the database holds
    with pytest.raises(SchemaMismatchError):  # a node set to one view refuses two views' keyframes, as before
        LoopClosureDetector.open(load_detector_config(None, "fgf_net", {"yaw_views": 1, "database_path": str(tmp_path / "db")}))
    four, _ = LoopClosureDetector.open(load_detector_config(None, "fgf_net", {
        "yaw_views": 4, "distance_threshold": 0.5, "database_path": str(tmp_path / "db4")}))
    four.process(kitti_frames(real_data)[0])
    four.save()
    with pytest.raises(SchemaMismatchError, match="yaw_views 0: tried 1 and 2 views"):
        _auto_detector(tmp_path, database_path=str(tmp_path / "db4"))
    empty, said = _auto_detector(tmp_path, database_path=str(tmp_path / "none"))
    assert empty.views_pending and said == []  # no keyframes: the first scan chooses


def _part_sweep_then_whole(real_data) -> list[Scan]:
    """A spinning sensor's driver starting with a part sweep: KITTI 00's frame 0 cut to 110 degrees ahead, then
    frames 1 and 2 whole."""
    frames = kitti_frames(real_data)[:3]
    azimuth = np.degrees(np.arctan2(frames[0].points[:, 1], frames[0].points[:, 0]))
    ahead = np.abs(azimuth) < 55
    part = Scan(frames[0].points[ahead], stamp_ns=SECOND, intensity=frames[0].intensity[ahead])
    return [part] + [Scan(f.points, stamp_ns=(i + 2) * SECOND, intensity=f.intensity) for i, f in enumerate(frames[1:])]


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_yaw_views_0_chooses_again_when_the_first_keyframe_was_a_part_sweep(real_data, tmp_path):
    """The first keyframe's 110 degrees choose one view; the next keyframe's whole sweep chooses two, and the first
    keyframe is described again from its stored cloud: the database is what a node set to two views would hold
    for those clouds, and a restart continues with two."""
    scans = _part_sweep_then_whole(real_data)
    assert azimuth_coverage_deg(scans[0].points) < 180 < azimuth_coverage_deg(scans[1].points)
    detector, said = _auto_detector(tmp_path)
    assert detector.process(scans[0]).keyframe_id is not None
    assert detector.model.yaw_views == 1 and len(said) == 1 and "chose 1" in said[0]
    detector.save()  # an autosave of the one-view keyframe: the save after the new choice replaces it whole
    for scan in scans[1:]:
        assert detector.process(scan).keyframe_id is not None
    assert detector.model.yaw_views == 2 and len(said) == 2, said
    assert "chose 2 instead of 1" in said[1] and "a part sweep" in said[1] and "the 1 keyframes so far" in said[1]
    fixed = LoopClosureDetector(load_detector_config(None, "fgf_net", {"num_threads": 1, "yaw_views": 2}))
    assert detector.database.schema == fixed.schema() and detector.threshold == pytest.approx(fixed.threshold)
    assert [detector.database.keyframe(i).keyframe_id for i in range(3)] == [0, 1, 2]
    first = detector.database.cloud(0)
    expected = [fixed.model.describe([fixed.model.prepare(Scan(first, stamp_ns=SECOND))])[0],
                *(fixed.model.describe([fixed.model.prepare(scan)])[0] for scan in scans[1:])]
    assert np.allclose(detector.database.descriptors(range(3)), np.stack(expected), atol=1e-5)
    detector.save()
    again, said_again = _auto_detector(tmp_path)
    assert again.model.yaw_views == 2 and len(again.database) == 3 and "chose 2" in said_again[0]
    # without stored clouds (no verification) nothing can be described again: it stays at one view and says why
    warned: list[str] = []
    bare = LoopClosureDetector(load_detector_config(None, "fgf_net", {"num_threads": 1, "verification": "none"}),
                               warn=warned.append, inform=lambda text: None)
    for scan in scans:
        bare.process(scan)
    assert bare.model.yaw_views == 1 and len(warned) == 1 and "set yaw_views: 2 for this sensor" in warned[0], warned
    # a narrow sensor stays at one view through the keyframes that may still choose again
    livox = np.load(real_data / "sequences/hku_mb.npz")
    narrow, said = _auto_detector(tmp_path / "narrow")
    for i in range(4):
        narrow.process(Scan(livox[f"xyz_{i:06d}"].astype(np.float32), stamp_ns=(i + 1) * SECOND))
    assert narrow.model.yaw_views == 1 and len(said) == 1


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_a_robot_standing_still_after_a_part_sweep_does_not_use_up_the_choice_of_views(real_data, tmp_path):
    """Scans skipped as not novel (no odometry, the same view again) are not keyframes: the whole sweep after
    more of them than AUTO_VIEWS_REVIEW_KEYFRAMES still chooses two views."""
    part, *whole = _part_sweep_then_whole(real_data)
    detector, said = _auto_detector(tmp_path, novelty_threshold=0.2)  # FGF-Net's default 0 keeps every scan
    assert detector.process(part).keyframe_id is not None and detector.model.yaw_views == 1
    for k in range(AUTO_VIEWS_REVIEW_KEYFRAMES + 2):
        still = detector.process(Scan(part.points, stamp_ns=SECOND + (k + 1) * SECOND // 10, intensity=part.intensity))
        assert still.skipped == "not novel", still
    assert detector.process(whole[0]).keyframe_id == 1
    assert detector.model.yaw_views == 2 and "chose 2 instead of 1" in said[-1], said


def test_yaw_views_0_needs_a_threshold_for_each_count_it_may_choose(tmp_path):
    sidecar = json.loads((CHECKPOINTS / "fgf_net.pt.json").read_text())
    for name in ("fgf_net.pt", "fgf_net.pt.json"):
        shutil.copy(CHECKPOINTS / name, tmp_path / name)
    one_view = {**sidecar, "distance_thresholds": {}}
    (tmp_path / "fgf_net.pt.json").write_text(json.dumps({**one_view, "yaw_views": 1}))
    with pytest.raises(ConfigError, match="yaw_views 0 may choose 2 views: `lpr calibrate --model fgf_net --yaw-views 2`"):
        LoopClosureDetector(load_detector_config(None, "fgf_net", {"checkpoint": str(tmp_path / "fgf_net.pt")}))
    fixed = LoopClosureDetector(load_detector_config(None, "fgf_net", {"checkpoint": str(tmp_path / "fgf_net.pt"),
                                                                        "yaw_views": 1}))
    assert fixed.threshold == pytest.approx(sidecar["distance_threshold"])  # the count it has still runs
