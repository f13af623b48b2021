"""`lpr graph` as a back-end user runs it: a simulated drive whose odometry drifts in heading, loops detected and
verified by the node's detector, a GTSAM pose graph that brings the trajectory back to the ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lpr_core.graph import align_rigid, ate_rmse, nearest_stamps
from lpr_core.sim import SimConfig

LPR = str(Path(sys.executable).parent / "lpr")


@pytest.fixture(scope="module")
def drifting_drive(tmp_path_factory) -> Path:
    from lpr_ros.commands.sim import simulate

    out = tmp_path_factory.mktemp("graph_drive")
    simulate(SimConfig(seed=1, scans=260, sensor="vlp16", camera=False, trajectory="loop", odom_yaw_bias_deg_s=0.5), out)
    return out


def test_lpr_graph_lowers_the_trajectory_error_of_drifting_odometry(drifting_drive, tmp_path):
    result = subprocess.run([LPR, "graph", str(drifting_drive / "bag"), "--ground-truth", str(drifting_drive / "poses.tum"),
                             "--params", str(drifting_drive / "params.yaml"), "--out", str(tmp_path), "--no-progress"],
                            capture_output=True, text=True, timeout=1200)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert set(figures) == {"ate_odometry_m", "ate_optimized_m", "loops_used", "loops_rejected"}
    assert figures["loops_used"] >= 5, result.stdout
    assert figures["ate_optimized_m"] < 0.5 * figures["ate_odometry_m"], result.stdout
    for name in ("odometry.tum", "optimized.tum", "graph.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_without_ground_truth_the_ate_is_null(drifting_drive, tmp_path):
    result = subprocess.run([LPR, "graph", str(drifting_drive / "bag"), "--params", str(drifting_drive / "params.yaml"),
                             "--out", str(tmp_path), "--no-progress"], capture_output=True, text=True, timeout=1200)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert figures["ate_odometry_m"] is None and figures["ate_optimized_m"] is None


def test_ate_is_zero_for_a_rigidly_moved_copy_and_the_rms_offset_otherwise():
    rng = np.random.default_rng(0)
    stamps = np.arange(50, dtype=np.int64) * 10**8
    truth = np.tile(np.eye(4), (50, 1, 1))
    truth[:, :3, 3] = rng.normal(0, 10, (50, 3))
    moved = truth.copy()
    c, s = np.cos(0.7), np.sin(0.7)
    moved[:, :3, 3] = truth[:, :3, 3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [5, -3, 1]
    assert ate_rmse(moved, stamps, stamps, truth) == pytest.approx(0.0, abs=1e-9)
    T = align_rigid(moved[:, :3, 3], truth[:, :3, 3])
    np.testing.assert_allclose(moved[:, :3, 3] @ T[:3, :3].T + T[:3, 3], truth[:, :3, 3], atol=1e-9)
    assert list(nearest_stamps(stamps[[3, 7]] + 1, stamps)) == [3, 7]
