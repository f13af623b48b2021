"""`lpr bench nn_blocks`: FPS and neighbour searches of lpr_core.nn at batch 1 with 2 torch threads (the node's budget).

Points are a random subset of KITTI object frame 000000 when the real data is present, else a synthetic street-like
cloud. Baselines: open3d's FPS alone (which loses the order), torch's batched FPS and torch brute-force kNN.
The octant search runs on the subset scaled into [-1, 1]; a raw scan is densest near the sensor, so r=0.1 holds far
more pairs (`pairs`) than on a ground-removed submap.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree

from lpr_core.nn import neighbors
from lpr_core.nn.neighbors import knn, octant_search
from lpr_core.nn.sampling import farthest_from_centroid, farthest_point_sample, fps_order
from lpr_core.timing import time_calls
from lpr_ros.benchmarks import BenchOptions, BenchRow, real_data_dir

SUITE = "nn_blocks"
THREADS = 2


def run(options: BenchOptions) -> list[BenchRow]:
    repeat = 3 if options.quick else 15
    source, cloud = _source_cloud(options.seed)
    rng = np.random.default_rng(options.seed)
    rows: list[BenchRow] = []

    def add(case: str, fn: Callable[[], object], **extra: float | int | str) -> None:
        rows.append(BenchRow(SUITE, case, time_calls(fn, repeat=repeat, warmup=1), {**extra, "source": source}))

    def subset(n: int) -> np.ndarray:
        return cloud[rng.choice(len(cloud), n, replace=len(cloud) < n)]

    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        for n, m in ((4096, 1024), (20000, 4096)):
            pts = subset(n)
            add(f"fps_order {n}->{m}", lambda pts=pts, m=m: fps_order(pts, m), points=n, samples=m)
            start = farthest_from_centroid(pts)
            add(f"  open3d FPS alone (input order) {n}->{m}", lambda pts=pts, m=m, s=start: _open3d_fps(pts, m, s),
                points=n, samples=m)
            if n <= 4096:  # the loops are baselines: one size is enough
                tensor = torch.from_numpy(pts.astype(np.float32))[None]
                add(f"  torch farthest_point_sample {n}->{m}", lambda t=tensor, m=m: farthest_point_sample(t, m),
                    points=n, samples=m)
        for n, k in ((1024, 32), (4096, 32), (20000, 16)):
            xyz = torch.from_numpy(subset(n).astype(np.float32))[None]
            add(f"knn k={k} on {n}", lambda xyz=xyz, k=k: knn(xyz, xyz, k), points=n, k=k)
            if n <= 4096:
                add(f"  torch brute-force knn k={k} on {n}", lambda xyz=xyz, k=k: _brute_knn(xyz, k), points=n, k=k)
        scaled = subset(4096)
        scaled = (scaled - scaled.mean(0)) / np.abs(scaled - scaled.mean(0)).max()  # [-1, 1], as MPOE-Net sees it
        ref = torch.from_numpy(scaled.astype(np.float32))[None]
        pairs = int(cKDTree(scaled[:2048]).count_neighbors(cKDTree(scaled), 0.1))  # its cost is linear in these
        add("octant_search 2048 in 4096, r=0.1", lambda: octant_search(ref[:, :2048], ref, 0.1), points=4096, queries=2048,
            pairs=pairs)
    finally:
        torch.set_num_threads(threads)
    return rows


def _open3d_fps(points: np.ndarray, m: int, start: int) -> np.ndarray:
    """open3d's C++ FPS on its own: the chosen points, in input order (fps_order adds indices and the FPS order)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.farthest_point_down_sample(m, start).points)


def _brute_knn(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """knn forced through the torch brute-force path (the comparison for the cKDTree default on CPU)."""
    saved = neighbors.BRUTE_FORCE_PAIRS
    neighbors.BRUTE_FORCE_PAIRS = 1 << 62
    try:
        return knn(xyz, xyz, k)
    finally:
        neighbors.BRUTE_FORCE_PAIRS = saved


def _source_cloud(seed: int) -> tuple[str, np.ndarray]:
    """KITTI object 000000 (xyz, 115k points), or a synthetic street-like cloud of the same size."""
    real = real_data_dir()
    path = real / "kitti_object" / "velodyne" / "000000.bin" if real else None
    if path is not None and path.exists():
        return "kitti", np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    rng = np.random.default_rng(seed)
    return "synthetic", rng.normal(size=(115_000, 3)) * [20.0, 20.0, 2.0]
