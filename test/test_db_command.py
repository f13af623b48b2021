"""`lpr db`: a saved map survives new weights or another model, re-described from its stored keyframe clouds."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from lpr_core.config import load_detector_config
from lpr_core.detector import LoopClosureDetector
from lpr_core.sim import SimConfig, simulate_drive

LPR = str(Path(sys.executable).parent / "lpr")
SECOND = 1_000_000_000


def lpr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([LPR, *args], capture_output=True, text=True, timeout=900)


def saved_map(scans: list, database: Path) -> LoopClosureDetector:
    """A Scan Context map of `scans` (stamps 1 s apart, from 0), saved at `database`; the detector that made it."""
    detector = LoopClosureDetector(load_detector_config(overrides={"database_path": str(database)}))
    for k, scan in enumerate(scans):
        scan.stamp_ns = k * SECOND
        detector.process(scan)
    detector.save()
    return detector


def test_rebuild_re_describes_a_saved_map_for_another_model_and_it_still_closes_loops(tmp_path):
    scans = [simulate_drive(SimConfig(seed=2, scans=12, camera=False, trajectory="loop")).frame(i).scan for i in range(0, 12, 3)]
    database = tmp_path / "map.lprdb"
    saved_map(scans, database)
    info = lpr("db", "info", str(database))
    assert info.returncode == 0 and "4 keyframes in 1 session(s), 4 with a stored cloud" in info.stdout, info.stdout
    same = lpr("db", "rebuild", str(database), "--model", "scan_context", "--out", str(tmp_path / "sc.lprdb"))
    assert same.returncode == 0, same.stderr
    assert "old vs rebuilt descriptor distance median" in same.stdout
    rebuilt = lpr("db", "rebuild", str(database), "--model", "fgf_net", "--checkpoint", "none", "-p", "distance_threshold=2.0")
    assert rebuilt.returncode == 0, rebuilt.stderr
    assert "rebuilt 4 keyframes with fgf_net" in rebuilt.stdout
    assert len(list(tmp_path.glob("map.lprdb.pre-rebuild-*"))) == 1  # the old map is kept
    # the rebuilt map is what an FGF-Net node with these weights loads, and a revisit matches its keyframes
    config = load_detector_config(model="fgf_net", overrides={"checkpoint": "none", "distance_threshold": 2.0,
                                                               "database_path": str(database), "max_loop_rate_hz": 0.0})
    second, note = LoopClosureDetector.open(config)
    assert note is None and len(second.database) == 4
    revisit = scans[1]
    revisit.stamp_ns = 1000 * SECOND
    loops = second.process(revisit).loops
    assert [loop.match_id for loop in loops] == [1]
    assert np.linalg.norm(loops[0].T_match_query[:3, 3]) < 0.5


def test_rebuild_at_yaw_views_0_is_not_decided_by_a_part_sweep_at_the_start(tmp_path):
    """A map whose first keyframe was a part sweep (a driver's first message) is rebuilt for the count of the whole
    sweeps after it, as the node would choose: two views, which a node set to two opens."""
    from lpr_core.geometry import azimuth_coverage_deg
    from lpr_core.scan import Scan

    scans = [simulate_drive(SimConfig(seed=2, scans=12, camera=False, trajectory="loop")).frame(i).scan for i in range(0, 12, 4)]
    azimuth = np.degrees(np.arctan2(scans[0].points[:, 1], scans[0].points[:, 0]))
    scans[0] = Scan(scans[0].points[np.abs(azimuth) < 55])
    database = tmp_path / "map.lprdb"
    first = saved_map(scans, database)
    assert azimuth_coverage_deg(first.database.cloud(0)) < 180 < azimuth_coverage_deg(first.database.cloud(1))
    rebuilt = lpr("db", "rebuild", str(database), "--model", "fgf_net", "--checkpoint", "none",
                  "-p", "distance_threshold=2.0")
    assert rebuilt.returncode == 0 and "rebuilt 3 keyframes with fgf_net" in rebuilt.stdout, rebuilt.stderr
    assert "yaw_views 0 (auto) chose 2" in rebuilt.stdout + rebuilt.stderr
    two_views = load_detector_config(model="fgf_net", overrides={"checkpoint": "none", "distance_threshold": 2.0,
                                                                  "yaw_views": 2, "database_path": str(database)})
    opened, note = LoopClosureDetector.open(two_views)
    assert note is None and len(opened.database) == 3
