"""`lpr detect`: the node's detector over a pose-labelled drive, scored against its poses, as a user runs it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lpr_core.config import load_detector_config

LPR = str(Path(sys.executable).parent / "lpr")
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
LOOP = ["sim:0:vlp16:loop", "--data-option", "sim.scans=100", "--data-option", "sim.spacing=2.0",
        "--data-option", "sim.camera=false", "-p", "exclusion_window_s=5", "-p", "max_loop_rate_hz=0"]


def lpr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([LPR, "detect", *args], capture_output=True, text=True, timeout=900)


def _loops(stdout: str) -> tuple[int, int]:
    found = re.search(r"(\d+) true / (\d+) false loops", stdout)
    assert found, stdout
    return int(found[1]), int(found[2])


def test_scan_context_closes_the_simulated_loop_without_false_loops_and_names_its_threshold(tmp_path: Path) -> None:
    out = tmp_path / "judged.csv"
    run = lpr(*LOOP, "--odometry", "drifted", "--out", str(out))
    assert run.returncode == 0, run.stderr
    true, false = _loops(run.stdout)
    assert true > 0 and false == 0, run.stdout
    found, revisits = map(int, re.search(r"(\d+) of (\d+) revisiting keyframes found", run.stdout).groups())
    assert 0 < found <= revisits, run.stdout
    assert "threshold 0.13, candidates up to 0.2," in run.stdout  # config/scan_context.yaml's thresholds
    per_keyframe = re.search(r"per keyframe ([\d.]+) ms median and ([\d.]+) ms p90", run.stdout)
    assert per_keyframe and 0 < float(per_keyframe[1]) <= float(per_keyframe[2]), run.stdout
    assert out.exists() and len(out.read_text().splitlines()) > true  # header + every judged candidate


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_a_learned_model_reports_the_threshold_calibrated_in_its_checkpoint() -> None:
    sidecar = json.loads((CHECKPOINTS / "fgf_net.pt.json").read_text())
    assert load_detector_config(model="fgf_net").yaw_views == 0  # chosen by the field of view: 2 for the simulated
    views = 2  # spinning sensor, and the threshold calibrated for that count
    calibrated = (sidecar.get("distance_thresholds") or {}).get(str(views), sidecar["distance_threshold"])
    run = lpr(*LOOP, "--model", "fgf_net")
    assert run.returncode == 0, run.stderr
    # what the detector ran with, not the config's 0 (= calibrated); with ICP the top_k candidates go to it whatever
    # their distance (config/fgf_net.yaml's candidate_threshold 2.0)
    assert f"threshold {calibrated:.4g}, candidates up to 2," in run.stdout
    _loops(run.stdout)


def test_a_bad_data_option_is_refused_naming_it() -> None:
    run = lpr("sim:0:vlp16:loop", "--data-option", "nosuch.scans=3")
    assert run.returncode == 2
    assert "--data-option 'nosuch.scans'" in run.stderr


@pytest.mark.skipif(not (CHECKPOINTS / "fgf_net.pt.json").exists(), reason="no shipped FGF-Net checkpoint")
def test_a_learned_model_with_the_node_defaults_closes_real_loops_without_false_ones(real_data: Path) -> None:
    """A real Livox recording with a drifting odometry: its false top-1 matches lie nearer in descriptor space than its
    true ones, so the thresholds calibrated on simulated drives tell them apart no better than chance (with those
    alone GCP-Net, MPOE-Net and PTNet-PLT found none of its revisits); the top_k candidates go to ICP, which decides."""
    hku = real_data / "sequences" / "hku_mb.npz"
    run = lpr(str(hku), "--model", "fgf_net", "--odometry", "drifted", "-p", "max_loop_rate_hz=0")
    assert run.returncode == 0, run.stderr
    true, false = _loops(run.stdout)
    assert true >= 5 and false == 0, run.stdout


def test_without_odometry_loop_consistency_holds_back_lone_false_loops(real_data: Path) -> None:
    """The real Livox sequence without odometry (no drift check): with loop_consistency 2 a loop needs a loop of one
    of the two keyframes before it, to a neighbouring match; lone false loops go, runs of true ones stay."""
    hku = str(real_data / "sequences" / "hku_mb.npz")
    off_run = lpr(hku, "--odometry", "none", "-p", "max_loop_rate_hz=0")
    off = _loops(off_run.stdout)
    on = lpr(hku, "--odometry", "none", "-p", "max_loop_rate_hz=0", "-p", "loop_consistency=2")
    assert on.returncode == 0, on.stderr
    true, false = _loops(on.stdout)
    assert false < off[1] and true > 0, (off, on.stdout)
    held = re.search(r"loop_consistency held back (\d+) true and (\d+) false loops", on.stdout)
    assert held and int(held.group(2)) > 0, on.stdout  # the false loops it removed are reported as held back
    assert "held back" not in off_run.stdout
