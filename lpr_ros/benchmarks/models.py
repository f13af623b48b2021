"""`lpr bench models`: per model, CPU latency per scan at batch 1 with 2 torch threads (the node's num_threads),
split into preprocessing (model.prepare: crop, ground removal, voxel grid, sampling), to_tensors (FPS ordering,
per-point features, image resize) and the network; forward MACs (torch's FlopCounterMode: FLOPs / 2) and the
process's peak memory. Each model runs in a fresh process, so its RSS is its own. A model whose config sets
yaw_views V runs its network on V turned copies of the scan (one batch), as its descriptors need.

The scan is a real KITTI scan (05/000002, ~127k points) when ../shared is present, else a simulated HDL-64 scan;
MMDF gets the simulator's camera image (or KITTI object frame 000000's image and calibration). Weights are untrained
(timings do not depend on them). Targets on the 2-core machine: fgf_net 30 ms, every model 100 ms end to end.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time

from lpr_core.timing import Timing
from lpr_ros.benchmarks import BenchOptions, BenchRow, real_data_dir

THREADS = 2


def _scan(needs_camera: bool):  # -> (Scan, str)
    data = real_data_dir()
    if needs_camera and data is not None:
        from lpr_core.io.readers import read_kitti_bin
        from lpr_ros.describe import kitti_object_camera

        path = data / "kitti_object" / "velodyne" / "000000.bin"
        scan = read_kitti_bin(path)
        scan.camera = kitti_object_camera(path)
        return scan, "KITTI object 000000 + image"
    if data is not None and not needs_camera:
        from lpr_core.io.readers import read_kitti_bin

        return read_kitti_bin(data / "kitti_odometry" / "sequences" / "05" / "velodyne" / "000002.bin"), "KITTI 05/000002"
    from lpr_core.sim import SimConfig, simulate_drive

    return simulate_drive(SimConfig(scans=1, camera=needs_camera, trajectory="loop")).frame(0).scan, "simulated HDL-64"


def measure(model_name: str, repeat: int) -> dict:
    """Time one model in this process (called in a fresh subprocess by run())."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from lpr_core.config import load_detector_config
    from lpr_core.models import load_model

    torch.set_num_threads(THREADS)
    overrides = {"checkpoint": "none", "distance_threshold": 1.0, "num_threads": THREADS}
    probe = load_detector_config(model=model_name, overrides={**overrides, "camera_extrinsic": [0.0] * 6})
    model = load_model(probe, warn=lambda text: None)
    scan, source = _scan(model.needs_camera)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    stages: dict[str, list[float]] = {"preprocess": [], "to_tensors": [], "network": [], "total": []}
    with torch.inference_mode():
        for r in range(repeat + 2):
            t0 = time.perf_counter()
            prepared = model.prepare(scan)
            t1 = time.perf_counter()
            inputs = model.to_tensors(model.views_of([prepared]))  # the config's yaw_views: that many scans a descriptor
            t2 = time.perf_counter()
            model.embed(inputs)
            t3 = time.perf_counter()
            if r >= 2:  # warm-up runs excluded
                for name, seconds in (("preprocess", t1 - t0), ("to_tensors", t2 - t1), ("network", t3 - t2), ("total", t3 - t0)):
                    stages[name].append(seconds)
        counter = FlopCounterMode(display=False)
        with counter:
            model.embed(inputs)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"model": model_name, "source": source, "points": len(scan), "parameters": model.parameter_count,
            "yaw_views": model.yaw_views,
            "macs_m": counter.get_total_flops() / 2e6, "peak_rss_mb": peak_mb,
            "rss_before_mb": rss_before / 1024, "stages": {k: v for k, v in stages.items()}}


def run(options: BenchOptions) -> list[BenchRow]:
    from lpr_core.models import available, model_class

    repeat = 5 if options.quick else 20
    rows = []
    for name in available():
        if not model_class(name).needs_checkpoint:
            continue
        code = f"import json; from lpr_ros.benchmarks.models import measure; print(json.dumps(measure({name!r}, {repeat})))"
        env = {**os.environ, "OMP_NUM_THREADS": str(THREADS)}
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=1800)
        if done.returncode != 0:
            rows.append(BenchRow("models", f"{name} FAILED", Timing.from_seconds([]), {"error": done.stderr.strip()[-200:]}))
            continue
        result = json.loads(done.stdout.strip().splitlines()[-1])
        for stage, samples in result["stages"].items():
            extra = {"points": result["points"], "scan": result["source"], "yaw_views": result["yaw_views"]}
            if stage == "total":
                extra |= {"params": result["parameters"], "MMACs": round(result["macs_m"], 1),
                          "peak_rss_mb": round(result["peak_rss_mb"], 1)}
            rows.append(BenchRow("models", f"{name} {stage}", Timing.from_seconds(samples), extra))
    return rows
