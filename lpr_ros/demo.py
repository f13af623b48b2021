"""`make demo`: simulate the default drive (an 80 s tour with three revisits, one driven in reverse), find its
loop closures offline (`lpr replay`) and live (the node over DDS, fed by `lpr play`), score both against the ground
truth, and close the loops in a GTSAM pose graph (`lpr graph`) that the drifting odometry is corrected by.

    python -m lpr_ros.demo --out demo_out

Writes OUT/drive/{bag,poses.tum,params.yaml}, OUT/replay.csv, OUT/live.csv, OUT/trajectory.png, OUT/loops.png and
OUT/graph/{odometry.tum,optimized.tum,graph.png}. Everything runs with the node's defaults (30 s window, ICP
verification, keyframes every metre of odometry, one loop a second).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lpr_core.config import load_detector_config
from lpr_core.evaluation import LoopProtocol, LoopScores, revisit_segments, score_candidates
from lpr_core.geometry import read_tum
from lpr_core.sim import SimConfig, simulate_drive
from lpr_ros.replay import read_candidates_csv, replay_bag, write_candidates_csv

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DEMO_PARAMS: dict[str, float] = {}  # the node's defaults
PROTOCOL = LoopProtocol(exclusion_window_s=30.0)  # ground truth under the node's default window


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("demo_out"))
    parser.add_argument("--seed", type=int, default=SimConfig.seed)
    parser.add_argument("--scans", type=int, default=SimConfig.scans)
    parser.add_argument("--no-live", action="store_true", help="skip the live node over DDS")
    args = parser.parse_args(argv)
    sim = SimConfig(seed=args.seed, scans=args.scans, camera=False)  # Scan Context needs no images: a smaller bag
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    bag, tum = ensure_drive(sim, out / "drive")
    stamps, poses = read_tum(tum)
    positions = poses[:, :3, 3]
    plot_trajectory(positions, stamps, out / "trajectory.png")
    print(f"trajectory with ground-truth revisits: {out / 'trajectory.png'}")

    config = load_detector_config(overrides=DEMO_PARAMS)
    print(f"\n== lpr replay {bag} (model {config.model}, threshold {config.distance_threshold}, "
          f"exclusion window {config.exclusion_window_s} s, verification {config.verification})")
    summary = replay_bag(bag, config)
    print(summary.text())
    write_candidates_csv(out / "replay.csv", summary.candidates)
    replay_rows = read_candidates_csv(out / "replay.csv", accepted_only=True)
    replay_scores = scores(replay_rows, summary.keyframe_stamps_ns, stamps, positions)
    print(f"replay: {replay_scores.text()}")

    live_rows = None
    if not args.no_live:
        print(f"\n== loop_closure_node over DDS, fed by `lpr play {bag}`")
        live_rows = run_live(bag, out / "live.csv", out / "node.log", len(stamps))
        live_scores = scores(live_rows, summary.keyframe_stamps_ns, stamps, positions)
        print(f"live:   {live_scores.text()}")
        same = len(live_rows) == len(replay_rows) and np.allclose(np.array(live_rows), np.array(replay_rows), rtol=0, atol=1e-6)
        print(f"live candidates {'equal' if same else 'DIFFER FROM'} the replay's ({len(live_rows)} vs {len(replay_rows)})")

    plot_loops(positions, stamps, replay_rows, out / "loops.png")
    print(f"\ntrajectory with the accepted loop closures: {out / 'loops.png'}")

    print(f"\n== lpr graph {bag} --ground-truth {tum} --out {out / 'graph'}")
    from lpr_ros.cli import main as lpr

    code = lpr(["graph", str(bag), "--ground-truth", str(tum), "--out", str(out / "graph")])
    print(f"odometry, optimized trajectory and ground truth: {out / 'graph' / 'graph.png'}")
    return code


def ensure_drive(sim: SimConfig, drive_dir: Path) -> tuple[Path, Path]:
    """The simulated drive's bag and ground truth, reused when an earlier run made the same drive."""
    from lpr_ros.commands.sim import simulate

    bag, tum, stamp = drive_dir / "bag", drive_dir / "poses.tum", drive_dir / "sim_config.json"
    wanted = json.dumps(asdict(sim), sort_keys=True)
    if bag.is_dir() and tum.is_file() and stamp.is_file() and stamp.read_text() == wanted:
        drive = simulate_drive(sim)
        segments = revisit_segments(drive.revisits())
        print(f"reusing {bag}: {len(drive)} {sim.sensor} scans along the {sim.trajectory} route, "
              f"{drive.path_length_m:.0f} m, ground-truth revisits in frames {segments}")
        return bag, tum
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    drive_dir.mkdir(parents=True, exist_ok=True)
    print(f"== lpr sim {drive_dir} (seed {sim.seed}, {sim.scans} scans)")
    simulate(sim, drive_dir)
    stamp.write_text(wanted)
    return bag, tum


def run_live(bag: Path, csv: Path, log: Path, scans: int) -> list[tuple[float, float, int, int, float]]:
    """Start loop_closure_node, play the bag's /points and /odom to it at the recorded pace, collect its loops."""
    from lpr_ros.live import NodeProcess, RosClient
    from lpr_ros.player import play_bag

    ros_args = [*(a for k, v in DEMO_PARAMS.items() for a in ("-p", f"{k}:={v}")),
                "-p", "qos_overrides./points.subscription.reliability:=reliable",
                "-p", "qos_overrides./odom.subscription.reliability:=reliable"]
    node = NodeProcess(ros_args, log)
    client = RosClient(node_name="lpr_demo_player")
    try:
        if not client.wait_for_subscriber(60):
            raise RuntimeError(f"loop_closure_node did not subscribe to /points; see {log}")
        t0 = time.monotonic()
        played = play_bag(client.node, bag, rate=1.0, topics=["/points", "/odom"])
        diag = client.wait_until(lambda d: int(d["scans_processed"]) + int(d["scans_dropped_queue_full"])
                                 + int(d["scans_malformed"]) >= scans, timeout=120)
        time.sleep(1.0)  # the last loop messages
        print(f"played {played} messages in {time.monotonic() - t0:.1f} s; node diagnostics: "
              + ", ".join(f"{k}={diag.get(k)}" for k in ("scans_processed", "scans_dropped_queue_full", "keyframes",
                                                          "loop_closures", "candidates_rejected", "latency_p50_ms",
                                                          "latency_max_ms")))
        candidates = client.loop_edges()
        if len(client.loop_rows()) != len(candidates) or any(len(r) != 2 for r in client.loop_rows()):
            raise RuntimeError("loop_closures and loop_closure_edges disagree")
    finally:
        client.close()
        node.stop(signal.SIGINT)
    write_candidates_csv(csv, candidates)
    return read_candidates_csv(csv)


def scores(rows: list[tuple[float, float, int, int, float]], keyframe_stamps_ns: list[int], stamps: np.ndarray,
           positions: np.ndarray) -> LoopScores:
    pairs = np.array([(round(q * 1e9), round(m * 1e9)) for q, m, *_ in rows], dtype=np.int64)
    return score_candidates(pairs, np.array(keyframe_stamps_ns), stamps, positions, PROTOCOL)


def _figure(panels: int = 1) -> tuple[Figure, list[Axes]]:
    """A figure of `panels` side by side; the first is a map (equal axes, metres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, panels, figsize=(7 * panels, 7), dpi=110, squeeze=False)
    ax = axes[0][0]
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig, list(axes[0])


def plot_trajectory(positions: np.ndarray, stamps: np.ndarray, path: Path) -> None:
    """The drive, with its ground-truth revisit frames marked."""
    from lpr_core.evaluation import revisit_mask

    mask = revisit_mask(positions, stamps, PROTOCOL)
    fig, (ax,) = _figure()
    ax.plot(positions[:, 0], positions[:, 1], "-", color="0.6", lw=1, label="drive")
    ax.plot(positions[0, 0], positions[0, 1], "ko", label="start")
    ax.scatter(positions[mask, 0], positions[mask, 1], s=8, c="tab:orange",
               label=f"revisit frames ({int(mask.sum())}, within {PROTOCOL.tp_radius_m:g} m of a frame "
                     f">{PROTOCOL.exclusion_window_s:g} s older)")
    length = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
    ax.set_title(f"simulated drive: {len(positions)} scans, {length:.0f} m")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(path, bbox_inches="tight")


def plot_loops(positions: np.ndarray, stamps: np.ndarray, rows: list[tuple[float, float, int, int, float]],
               path: Path) -> None:
    """Left: the drive with each accepted loop closure's query and match joined (green true, red false; a true
    one joins two nearly equal positions). Right: the matched frame against the query frame."""
    fig, (ax, frames) = _figure(2)
    ax.plot(positions[:, 0], positions[:, 1], "-", color="0.6", lw=1)
    stamps_s = stamps * 1e-9
    true = false = 0
    for q, m, *_ in rows:
        qi, mi = int(np.abs(stamps_s - q).argmin()), int(np.abs(stamps_s - m).argmin())
        a, b = positions[qi], positions[mi]
        ok = bool(np.linalg.norm(a - b) < PROTOCOL.tp_radius_m)
        true, false = true + ok, false + (not ok)
        colour = "tab:green" if ok else "tab:red"
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=colour, lw=1.2, alpha=0.8)
        ax.plot(a[0], a[1], ".", color=colour, ms=4)
        frames.plot(qi, mi, ".", color=colour, ms=4)
    ax.set_title(f"verified loop closures (Scan Context + ICP): {true} true, {false} false")
    frames.set_xlim(0, len(positions))
    frames.set_ylim(0, len(positions))
    frames.set_xlabel("query frame")
    frames.set_ylabel("matched frame")
    frames.set_title("which earlier frame each revisit matched")
    fig.savefig(path, bbox_inches="tight")


if __name__ == "__main__":
    sys.exit(main())
