"""Simulator realism, measured: the same statistics for simulated scans and for the real scans in
../shared/data/real, as a Markdown table and a picture of both (`lpr sim --report`).

Statistics, each a mean over the scans of a set except the pooled percentiles:
- points per scan;
- ground share: points with z < -1.4 m in the sensor frame (the road lies ~1.73 m below a KITTI HDL-64);
- Scan Context bin occupancy: the share of the 20 x 60 polar bins (80 m) whose Scan Context value is positive,
  i.e. that hold a point above -2 m (the descriptor adds lidar_height_m = 2 m);
- intensity p10 / p50 / p90 and the share of zero intensities, pooled over the set's points, on a 0-255 scale
  (KITTI's 0-1 reflectance x 255; the simulator's published scale divided by its SimConfig.intensity_max x 255;
  MulRan's npz intensities are 0-255 already);
- range p10 / p50 / p90 (metres, pooled);
- vertical structure: the share of points above the sensor (z > 0) and the pooled z p95.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lpr_core.models.scan_context import ScanContext
    from lpr_core.sim.config import SimConfig

GROUND_Z_M = -1.4
KITTI_SEQUENCES = ("00", "02", "05", "06", "08")
MULRAN_NPZ = "sequences/riverside02_281.npz"
MULRAN_KEYFRAMES = (0, 50, 100, 150, 200)


@dataclass
class ScanSet:
    """Scans of one source, as (points N x 3 in the sensor frame, intensity on a 0-255 scale)."""

    name: str
    scans: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    note: str = ""


@dataclass(frozen=True)
class RealismStats:
    name: str
    scans: int
    points_per_scan: float
    ground_share: float
    sc_occupancy: float
    intensity_pct: tuple[float, float, float]  # p10, p50, p90 on 0-255
    intensity_zero_share: float
    range_pct: tuple[float, float, float]  # p10, p50, p90, metres
    above_sensor_share: float
    z_p95: float
    note: str = ""


def sc_occupancy(points: np.ndarray) -> float:
    """Share of the reference Scan Context's 20 x 60 bins (80 m) with a positive value (a point above -2 m)."""
    return float((_scan_context().describe_points(np.asarray(points, dtype=np.float32)) > 0).mean())


@cache
def _scan_context() -> ScanContext:
    """The reference Scan Context (20 rings x 60 sectors, 80 m), built once."""
    from lpr_core.models.scan_context import ScanContext, ScanContextParams
    from lpr_core.preprocess import PreprocessConfig

    return ScanContext(ScanContextParams(), PreprocessConfig())


def measure(scan_set: ScanSet) -> RealismStats:
    """The realism statistics of one set of scans."""
    if not scan_set.scans:
        raise ValueError(f"{scan_set.name}: no scans to measure")
    points = [np.asarray(p, dtype=np.float64) for p, _ in scan_set.scans]
    intensity = np.concatenate([np.asarray(i, dtype=np.float64) for _, i in scan_set.scans])
    allp = np.concatenate(points)
    r = np.linalg.norm(allp, axis=1)
    return RealismStats(
        name=scan_set.name,
        scans=len(points),
        points_per_scan=float(np.mean([len(p) for p in points])),
        ground_share=float(np.mean([(p[:, 2] < GROUND_Z_M).mean() for p in points])),
        sc_occupancy=float(np.mean([sc_occupancy(p) for p in points])),
        intensity_pct=tuple(float(v) for v in np.percentile(intensity, [10, 50, 90])),
        intensity_zero_share=float((intensity <= 0.5).mean()),
        range_pct=tuple(float(v) for v in np.percentile(r, [10, 50, 90])),
        above_sensor_share=float(np.mean([(p[:, 2] > 0).mean() for p in points])),
        z_p95=float(np.percentile(allp[:, 2], 95)),
        note=scan_set.note,
    )


# --- sources ---------------------------------------------------------------------------------------------------
def simulated_set(config: SimConfig, n_scans: int, name: str | None = None) -> ScanSet:
    """n_scans frames spread evenly over the drive of a SimConfig (intensity rescaled to 0-255)."""
    from lpr_core.sim.drive import simulate_drive

    drive = simulate_drive(config)
    full_scale = float(getattr(drive.config, "intensity_max", 255.0))
    picks = np.unique(np.linspace(0, len(drive) - 1, max(1, n_scans)).round().astype(int))
    out = ScanSet(name or f"sim {drive.config.sensor} ({drive.config.trajectory}, seed {drive.config.seed})")
    for i in picks:
        scan = drive.frame(int(i)).scan
        out.scans.append((scan.points, np.asarray(scan.intensity, dtype=np.float64) * (255.0 / full_scale)))
    out.note = f"frames {', '.join(str(int(i)) for i in picks)} of {len(drive)}"
    return out


def real_sets(real_dir: Path | None) -> tuple[list[ScanSet], list[str]]:
    """KITTI frame 0 of each odometry sequence and MulRan Riverside keyframes, where present; notes on what is not."""
    from lpr_core.io.readers import read_kitti_bin

    notes: list[str] = []
    if real_dir is None or not Path(real_dir).is_dir():
        return [], [f"no real data folder ({real_dir}): real columns skipped"]
    real_dir = Path(real_dir)
    sets: list[ScanSet] = []
    kitti = ScanSet("real KITTI HDL-64 (frame 0 of 00 02 05 06 08)")
    for seq in KITTI_SEQUENCES:
        path = real_dir / "kitti_odometry" / "sequences" / seq / "velodyne" / "000000.bin"
        if not path.is_file():
            notes.append(f"{path} absent: skipped")
            continue
        scan = read_kitti_bin(path)
        kitti.scans.append((scan.points, np.asarray(scan.intensity, dtype=np.float64) * 255.0))
    if kitti.scans:
        kitti.note = "reflectance 0-1 x 255"
        sets.append(kitti)
    npz = real_dir / MULRAN_NPZ
    if npz.is_file():
        data = np.load(npz)
        mulran = ScanSet("real MulRan Riverside02 OS1-64 (keyframes)",
                         note="keyframes downsampled to ~12.5k points: ground share and point count not comparable")
        for k in MULRAN_KEYFRAMES:
            key = f"xyz_{k:06d}"
            if key in data.files:
                mulran.scans.append((data[key].astype(np.float64), data[f"intensity_{k:06d}"].astype(np.float64)))
        if mulran.scans:
            sets.append(mulran)
    else:
        notes.append(f"{npz} absent: MulRan skipped")
    return sets, notes


# --- output ----------------------------------------------------------------------------------------------------
def markdown_table(stats: Sequence[RealismStats]) -> str:
    """One row per statistic, one column per set of scans."""
    rows = [
        ("scans", lambda s: f"{s.scans}"),
        ("points per scan", lambda s: f"{s.points_per_scan:,.0f}"),
        (f"ground share (z < {GROUND_Z_M:g} m)", lambda s: f"{s.ground_share:.2f}"),
        ("Scan Context bin occupancy", lambda s: f"{s.sc_occupancy:.2f}"),
        ("intensity p10 / p50 / p90 (0-255)", lambda s: "/".join(f"{v:.0f}" for v in s.intensity_pct)),
        ("intensity = 0 share", lambda s: f"{s.intensity_zero_share:.3f}"),
        ("range p10 / p50 / p90 (m)", lambda s: "/".join(f"{v:.1f}" for v in s.range_pct)),
        ("points above the sensor (z > 0)", lambda s: f"{s.above_sensor_share:.3f}"),
        ("z p95 (m)", lambda s: f"{s.z_p95:.2f}"),
    ]
    lines = ["| statistic | " + " | ".join(s.name for s in stats) + " |",
             "|---|" + "---:|" * len(stats)]
    lines += [f"| {label} | " + " | ".join(fmt(s) for s in stats) + " |" for label, fmt in rows]
    return "\n".join(lines)


def plot_top_views(sets: Sequence[ScanSet], path: Path, pick: Iterable[int] | None = None) -> None:
    """Top views (colour = height) of one scan of each set side by side, over each set's z and intensity histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lpr_core.files import atomic_write

    sets = list(sets)
    picks = list(pick) if pick is not None else [len(s.scans) // 2 for s in sets]
    fig, axes = plt.subplots(3, len(sets), figsize=(6 * len(sets), 12), dpi=100, squeeze=False,
                             gridspec_kw={"height_ratios": [3, 1, 1]})
    for k, (s, i) in enumerate(zip(sets, picks, strict=True)):
        points, _ = s.scans[i]
        inside = np.max(np.abs(points[:, :2]), axis=1) < 50.0
        ax = axes[0][k]
        ax.scatter(points[inside, 0], points[inside, 1], c=np.clip(points[inside, 2], -2.5, 3.0), s=0.05, cmap="viridis",
                   rasterized=True)
        ax.set_aspect("equal")
        ax.set_xlim(-50, 50)
        ax.set_ylim(-50, 50)
        ax.set_title(f"{s.name}\nscan {i + 1} of {len(s.scans)}: {len(points):,} points (colour: z, -2.5..3 m)", fontsize=9)
        allp = np.concatenate([p for p, _ in s.scans])
        intensity = np.concatenate([v for _, v in s.scans])
        axes[1][k].hist(np.clip(allp[:, 2], -3, 6), bins=90, range=(-3, 6), density=True, color="tab:blue")
        axes[1][k].axvline(GROUND_Z_M, color="k", lw=0.8, ls="--")
        axes[1][k].set_xlabel(f"z (m), all {len(s.scans)} scans; dashed: the ground cut at {GROUND_Z_M:g} m", fontsize=8)
        axes[2][k].hist(np.clip(intensity, 0, 255), bins=64, range=(0, 255), density=True, color="tab:orange")
        axes[2][k].set_xlabel("intensity on a 0-255 scale", fontsize=8)
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png")
    plt.close(fig)


@dataclass(frozen=True)
class RealismReport:
    table: str
    stats: list[RealismStats]
    notes: list[str]
    markdown_path: Path
    png_path: Path


def realism_report(sim_sets: Sequence[ScanSet], real_dir: Path | None, out_dir: Path) -> RealismReport:
    """Measure the simulated sets and the real ones, write OUT/realism.md and OUT/realism.png."""
    from lpr_core.files import atomic_write_text

    real, notes = real_sets(real_dir)
    sets = [*sim_sets, *real]
    stats = [measure(s) for s in sets]
    table = markdown_table(stats)
    notes = notes + [f"{s.name}: {s.note}" for s in sets if s.note]
    out_dir = Path(out_dir)
    md, png = out_dir / "realism.md", out_dir / "realism.png"
    atomic_write_text(md, "# Simulator realism\n\n" + table + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    plot_top_views(sets, png)
    return RealismReport(table, stats, notes, md, png)
