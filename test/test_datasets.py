"""Data sources on real files: KITTI sequence folders, a MulRan PCD folder with SC-A-LOAM poses, a PointNetVLAD
benchmark fixture, and a simulated drive's ROS 2 bag with odometry and with KISS-ICP pseudo-labels."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lpr_core.datasets import bag as bag_source
from lpr_core.datasets.base import PlaceSequence, open_dataset
from lpr_core.datasets.kitti import NOMINAL_TR
from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.geometry import write_tum
from lpr_core.io.readers import read_kitti_bin, read_kitti_poses, read_pcd

KITTI_00_FRAMES = [0, 2, 4, 6, 8, 94, 95, 198, 199]
# A KITTI-like LiDAR -> camera 0 transform (the axis swap with KITTI's lever arm of about 0.27 m).
TR_WITH_LEVER = NOMINAL_TR[:3].copy()
TR_WITH_LEVER[:, 3] = [-0.004, -0.076, -0.272]


# --- KITTI -------------------------------------------------------------------------------------------------------------
def test_kitti_sequences_folder_gives_one_sequence_per_folder_with_lidar_poses(real_data: Path) -> None:
    root = real_data / "kitti_odometry" / "sequences"
    sequences = open_dataset(str(root))
    assert [Path(s.name.split(":", 1)[1].split("#")[0]).name for s in sequences] == ["00", "02", "05", "06", "08"]
    assert len({s.group for s in sequences}) == 5  # different sequences never share a place
    s00 = sequences[0]
    assert len(s00) == len(KITTI_00_FRAMES)
    camera = read_kitti_poses(root / "00" / "poses.txt")[KITTI_00_FRAMES]
    # positions are the camera's (no Tr in the mini calib) in a z-up frame: x = camera z, y = -camera x
    np.testing.assert_allclose(s00.positions[:, 0], camera[:, 2, 3], atol=1e-9)
    np.testing.assert_allclose(s00.positions[:, 1], -camera[:, 0, 3], atol=1e-9)
    assert s00.positions[1, 0] > 1.0 and abs(s00.positions[1, 1]) < 0.1  # the car drives forward along LiDAR x
    far = np.linalg.norm(s00.positions[5:] - s00.positions[0], axis=1)
    assert np.all((far > 75) & (far < 110))  # frames 94-95 and 198-199 are another place
    times = np.loadtxt(root / "00" / "times.txt")
    np.testing.assert_allclose(s00.stamps_ns * 1e-9, times[KITTI_00_FRAMES], atol=1e-9)
    scan = s00.scan(1)
    assert scan.stamp_ns == s00.stamps_ns[1] and scan.frame_id == "velodyne" and len(scan) > 100_000
    np.testing.assert_array_equal(scan.points, read_kitti_bin(root / "00" / "velodyne" / "000002.bin").points)
    assert not s00.has_camera
    with pytest.raises(ConfigError, match="applies to bags"):
        open_dataset(str(root / "00"), poses="kiss-icp")


def test_kitti_tr_changes_distances_by_at_most_twice_the_lever_arm(real_data: Path, tmp_path: Path) -> None:
    source = real_data / "kitti_odometry" / "sequences" / "00"
    folder = tmp_path / "00"
    folder.mkdir()
    (folder / "velodyne").symlink_to(source / "velodyne")
    for name in ("poses.txt", "times.txt"):
        shutil.copy(source / name, folder / name)
    calib = (source / "calib.txt").read_text().rstrip("\n")
    (folder / "calib.txt").write_text(calib + "\nTr: " + " ".join(f"{v:.6e}" for v in TR_WITH_LEVER.ravel()) + "\n")
    nominal, = open_dataset(str(source))
    calibrated, = open_dataset(str(folder))
    np.testing.assert_allclose(calibrated.positions[0], 0.0, atol=1e-6)  # the first LiDAR pose is the origin

    def distances(seq: PlaceSequence) -> np.ndarray:
        return np.linalg.norm(seq.positions[:, None] - seq.positions[None], axis=-1)

    change = np.abs(distances(calibrated) - distances(nominal))
    lever = np.linalg.norm(TR_WITH_LEVER[:, 3])
    assert 0.01 < change.max() <= 2 * lever  # 00 turns between frame 8 and 94: the lever arm shows, within bounds


# --- PCD folders -------------------------------------------------------------------------------------------------------
def test_mulran_scans_folder_takes_rows_by_file_number_and_stamps_from_times(real_data: Path) -> None:
    root = real_data / "mulran_kaist03"
    seq, = open_dataset(str(root / "Scans"))
    assert len(seq) == 21
    rows = read_kitti_poses(root / "optimized_poses.txt")[:21]
    np.testing.assert_allclose(seq.poses, rows)
    first = (root / "times.txt").read_text().split()[0]  # decimal seconds, kept exact to the nanosecond
    assert seq.stamps_ns[0] == int(first.replace(".", "").ljust(19, "0"))
    assert np.all(np.diff(seq.stamps_ns) > 0)
    scan = seq.scan(3)
    assert scan.stamp_ns == seq.stamps_ns[3] and len(scan) == len(read_pcd(root / "Scans" / "000003.pcd"))


def test_pcd_folder_with_tum_poses_by_row_or_interpolated_at_file_stamps(real_data: Path, tmp_path: Path) -> None:
    scans = sorted((real_data / "mulran_kaist03" / "Scans").glob("*.pcd"))[:6]
    poses = read_kitti_poses(real_data / "mulran_kaist03" / "optimized_poses.txt")[:6]
    stamps = 1_600_000_000_000_000_000 + np.arange(6, dtype=np.int64) * 100_000_000
    by_row = tmp_path / "by_row"
    by_row.mkdir()
    for k, path in enumerate(scans):
        (by_row / f"scan_{k}.pcd").symlink_to(path)
    write_tum(by_row / "trajectory.tum", stamps, poses)
    seq, = open_dataset(str(by_row))
    np.testing.assert_array_equal(seq.stamps_ns, stamps)
    np.testing.assert_allclose(seq.positions, poses[:, :3, 3], atol=1e-6)

    # scans named by their ns stamps, halfway between the trajectory's: interpolated; one beyond it: left out
    named = tmp_path / "named"
    named.mkdir()
    for k in range(3):
        (named / f"{stamps[k] + 50_000_000}.pcd").symlink_to(scans[k])
    (named / f"{stamps[-1] + 5_000_000_000}.pcd").symlink_to(scans[5])
    write_tum(named / "poses.tum", stamps, poses)
    seq, = open_dataset(str(named))
    assert len(seq) == 3 and seq.skipped == 1
    np.testing.assert_allclose(seq.positions, (poses[:3, :3, 3] + poses[1:4, :3, 3]) / 2, atol=1e-6)


def test_pcd_folder_without_poses_says_what_it_looked_for(real_data: Path, tmp_path: Path) -> None:
    (tmp_path / "000000.pcd").symlink_to(real_data / "mulran_kaist03" / "Scans" / "000000.pcd")
    with pytest.raises(FileFormatError, match=r"no pose file \(poses.tum"):
        open_dataset(str(tmp_path))


# --- PointNetVLAD ------------------------------------------------------------------------------------------------------
def _write_run(run: Path, folder: str, csv_name: str, rows: list[tuple[int, float, float]], rng: np.random.Generator,
               missing: int | None = None) -> None:
    (run / folder).mkdir(parents=True)
    lines = ["timestamp,northing,easting"]
    for stamp, northing, easting in rows:
        lines.append(f"{stamp},{northing},{easting}")
        if stamp != missing:
            rng.uniform(-1, 1, size=(4096, 3)).astype("<f8").tofile(run / folder / f"{stamp}.bin")
    (run / csv_name).write_text("\n".join(lines) + "\n")


def test_pointnetvlad_runs_share_one_group_with_northing_easting_positions(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    root = tmp_path / "benchmark_datasets"
    base = 1_400_000_000_000_000  # Oxford stamps are microseconds
    run_a = [(base + 2_000_000, 5735712.0, 620084.0), (base, 5735700.0, 620080.0), (base + 4_000_000, 5735690.0, 620070.0)]
    run_b = [(base + 9_000_000_000, 5735711.0, 620085.0), (base + 9_002_000_000, 5735650.0, 620020.0)]
    _write_run(root / "oxford" / "2014-05-19", "pointcloud_20m", "pointcloud_locations_20m.csv", run_a, rng,
               missing=base + 4_000_000)
    _write_run(root / "oxford" / "2014-05-19", "pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv",
               run_a[:2], rng)
    _write_run(root / "oxford" / "2014-06-24", "pointcloud_20m", "pointcloud_locations_20m.csv", run_b, rng)
    a, b = open_dataset(str(root))
    assert a.group == b.group  # one map frame: a query of one run finds its place in the other
    assert len(a) == 2 and len(b) == 2  # the test set; the row without a .bin is left out
    np.testing.assert_array_equal(a.stamps_ns, [base * 1000, (base + 2_000_000) * 1000])  # sorted, us -> ns
    np.testing.assert_allclose(a.positions, [[5735700.0, 620080.0, 0.0], [5735712.0, 620084.0, 0.0]])
    raw = np.fromfile(root / "oxford" / "2014-05-19" / "pointcloud_20m" / f"{base}.bin", dtype="<f8").reshape(-1, 3)
    scan = a.scan(0)
    assert scan.stamp_ns == a.stamps_ns[0] and len(scan) == 4096
    np.testing.assert_allclose(scan.points, raw * 25.0, rtol=1e-6)  # the default scale_m
    training, = open_dataset(str(root / "oxford" / "2014-05-19"), options={"pointnetvlad": {"submaps":
                                                                                           "pointcloud_20m_10overlap",
                                                                                           "scale_m": 1.0}})
    assert len(training) == 2 and np.abs(training.scan(0).points).max() <= 1.0
    with pytest.raises(ConfigError, match="unknown pointnetvlad option"):
        open_dataset(str(root), options={"pointnetvlad": {"scale": 2}})


# --- bags --------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory: pytest.TempPathFactory):  # -> (Drive, Path)
    from lpr_core.sim import SimConfig, simulate_drive
    from lpr_ros.bags import write_drive_bag

    drive = simulate_drive(SimConfig(seed=3, scans=60, sensor="vlp16", camera=False, trajectory="loop"))
    path = tmp_path_factory.mktemp("bag") / "drive"
    write_drive_bag(drive, path)
    return drive, path


@pytest.fixture
def cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("LPR_CACHE_DIR", str(tmp_path / "cache"))
    yield tmp_path / "cache"
    bag_source.set_default_poses("gt")


def test_bag_gt_poses_are_its_odometry_at_the_scan_stamps(drive_bag, cache_dir: Path) -> None:
    drive, path = drive_bag
    seq, = open_dataset(str(path))
    np.testing.assert_array_equal(seq.stamps_ns, drive.stamps_ns)
    np.testing.assert_allclose(seq.poses, drive.odom_poses, atol=1e-9)
    assert seq.max_positive_gap_s == 0.0 and seq.drift_fraction == 0.0
    later, earlier = seq.scan(7), seq.scan(2)  # out of order: a seek
    assert (later.stamp_ns, earlier.stamp_ns) == (drive.stamps_ns[7], drive.stamps_ns[2])
    again, = open_dataset(str(path / next(p.name for p in path.iterdir() if p.suffix == ".db3")))
    assert again.name == seq.name and len(seq.scan(3)) == len(again.scan(3))
    with pytest.raises(ConfigError, match="no Odometry topic /nope"):
        open_dataset(str(path), options={"bag": {"odom_topic": "/nope"}})


def test_bag_kiss_icp_pseudo_labels_track_ground_truth_and_carry_the_gap_hint(drive_bag, cache_dir: Path) -> None:
    drive, path = drive_bag
    bag_source.set_default_poses("kiss-icp")  # as `lpr train --poses kiss-icp` does; a plain open gets pseudo-labels
    seq, = open_dataset(str(path), options={"bag": {"kiss_icp": {"max_num_threads": 2}}})
    truth = np.linalg.inv(drive.gt_poses[0])[None] @ drive.gt_poses
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))])
    error = np.linalg.norm(seq.positions - truth[:, :3, 3], axis=1)
    assert travelled[-1] > 50
    assert np.all(error <= 1.0 + 0.03 * travelled), error.max()
    assert seq.max_positive_gap_s == 10.0 and seq.drift_fraction > 0
    cached = list((cache_dir / "kiss-icp-poses").glob("*.npz"))
    assert len(cached) == 1
    again, = open_dataset(str(path), options={"bag": {"kiss_icp": {"max_num_threads": 2}}})  # from the cache
    np.testing.assert_array_equal(again.poses, seq.poses)


# --- the prepared cache's keys -----------------------------------------------------------------------------------------
def test_the_prepared_cache_keeps_drives_of_one_name_with_other_options_apart(tmp_path: Path) -> None:
    from lpr_core.config import load_detector_config
    from lpr_core.datasets.cache import PreparedCache
    from lpr_core.models import load_model

    model = load_model(load_detector_config(None, "scan_context"), warn=lambda text: None)
    cache = PreparedCache(tmp_path, model)
    near, far = (open_dataset("sim:3:vlp16", options={"sim": {"scans": 3, "spacing": s, "camera": False}})[0]
                 for s in (0.5, 4.0))
    assert near.name == far.name  # the tables' name is the same drive ...
    assert cache.path(near, 2) != cache.path(far, 2)  # ... but 1 m and 8 m along it are other scans
    a, b = cache.get(near, 2), cache.get(far, 2)
    assert len(list(tmp_path.rglob("*.npz"))) == 2
    assert a.points.shape != b.points.shape or not np.allclose(a.points, b.points)
    again = open_dataset("sim:3:vlp16", options={"sim": {"scans": 3, "spacing": 0.5, "camera": False}})[0]
    assert cache.path(again, 2) == cache.path(near, 2)  # the same options find the same files

    # npz sequences are named by their file's stem: two folders' sequence.npz must not share cache files
    rng = np.random.default_rng(0)
    for folder in ("one", "two"):
        (tmp_path / folder).mkdir()
        np.savez(tmp_path / folder / "sequence.npz", poses=np.eye(4)[None], stamps=np.zeros(1), sensor="test",
                 xyz_000000=rng.uniform(-20, 20, (2000, 3)).astype(np.float16),
                 intensity_000000=np.ones(2000, np.float32))
    one, two = (open_dataset(str(tmp_path / f / "sequence.npz"))[0] for f in ("one", "two"))
    assert one.name == two.name and cache.path(one, 0) != cache.path(two, 0)
    assert not np.allclose(cache.get(one, 0).points[:10], cache.get(two, 0).points[:10])


def test_the_cache_filled_by_two_processes_holds_what_one_process_prepares(tmp_path: Path) -> None:
    from lpr_core.config import load_detector_config
    from lpr_core.datasets.cache import PreparedCache
    from lpr_core.models import load_model

    model = load_model(load_detector_config(None, "scan_context"), warn=lambda text: None)
    drives = [open_dataset(spec, options={"sim": {"scans": 3, "camera": False}})[0] for spec in ("sim:3:vlp16", "sim:4:hdl64")]
    one, two = PreparedCache(tmp_path / "one", model), PreparedCache(tmp_path / "two", model)
    two.get(drives[1], 0)  # one scan already cached: not prepared again
    told: list[int] = []
    assert one.fill(drives, workers=1) == 6
    assert two.fill(drives, workers=2, done=told.append) == 5
    assert sum(told) == 6 and told[0] == 1  # the cached scan first, then each one prepared
    files = sorted(f.relative_to(tmp_path / "one") for f in (tmp_path / "one").rglob("*.npz"))
    assert len(files) == 6 and files == sorted(f.relative_to(tmp_path / "two") for f in (tmp_path / "two").rglob("*.npz"))
    for d in drives:
        for i in range(3):
            assert np.array_equal(one.get(d, i).points, two.get(d, i).points)
    assert two.fill(drives, workers=2) == 0


_PREPARE_ONE = """
import sys
import lpr_core
from lpr_core.config import load_detector_config
from lpr_core.datasets.base import open_dataset
from lpr_core.datasets.cache import PreparedCache
from lpr_core.models import load_model
model = load_model(load_detector_config(None, "scan_context"), warn=lambda text: None)
drive = open_dataset("sim:3:vlp16", options={"sim": {"scans": 2, "camera": False}})[0]
print(lpr_core.__file__, len(PreparedCache(sys.argv[1], model).get(drive, 1).points))
"""


def test_samples_prepared_by_older_code_are_not_read_after_an_upgrade(tmp_path: Path) -> None:
    """An upgrade that changes how scans are prepared, under the same settings, prepares them again; one that changes
    only code that does not make samples (the losses) reads them from the cache."""
    import lpr_core
    from lpr_core.resources import config_dir

    shutil.copytree(Path(lpr_core.__file__).parent, tmp_path / "lpr_core", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"

    def prepare() -> int:
        env = {**os.environ, "PYTHONPATH": str(tmp_path), "LPR_CONFIG_DIR": str(config_dir())}
        out = subprocess.run([sys.executable, "-c", _PREPARE_ONE, str(cache)], cwd=tmp_path, env=env,
                             capture_output=True, text=True, check=True).stdout.split()
        assert Path(out[0]).is_relative_to(tmp_path)  # the copy runs, not the installed package
        return int(out[1])

    before = prepare()
    assert before > 100 and len(list(cache.rglob("*.npz"))) == 1

    # the "upgrade": preprocessing now keeps half the points (same settings, so the same settings digest)
    with open(tmp_path / "lpr_core" / "preprocess.py", "a", encoding="utf-8") as f:
        f.write("\n_call = Preprocessor.__call__\n"
                "Preprocessor.__call__ = lambda self, scan: (lambda p: replace(p, points=p.points[: len(p.points) // 2],"
                " intensity=None))(_call(self, scan))\n")
    assert prepare() == before // 2
    assert len(list(cache.rglob("*.npz"))) == 2  # the old sample stays (another version may still read it)

    with open(tmp_path / "lpr_core" / "train" / "losses.py", "a", encoding="utf-8") as f:
        f.write("\n# a change that makes no sample\n")
    assert prepare() == before // 2
    assert len(list(cache.rglob("*.npz"))) == 2


def test_lpr_cache_lists_the_folders_and_prune_deletes_only_those_this_version_never_reads(tmp_path: Path) -> None:
    from lpr_core.config import load_detector_config
    from lpr_core.datasets.cache import PreparedCache
    from lpr_core.models import load_model

    model = load_model(load_detector_config(None, "scan_context"), warn=lambda text: None)
    cache = PreparedCache(tmp_path, model)
    drive = open_dataset("sim:3:vlp16", options={"sim": {"scans": 2, "camera": False}})[0]
    cache.get(drive, 1)
    current = cache.path(drive, 1)
    written = current.stat().st_mtime_ns
    digest = tmp_path / model.preprocessing.digest()
    older = digest / "0123456789ab" / current.parent.name  # what an earlier version of the code wrote
    older.mkdir(parents=True)
    shutil.copy(current, older / current.name)
    unlayered = digest / f"sim_3_vlp16-{'a' * 10}"  # the layout before the code level
    unlayered.mkdir()
    shutil.copy(current, unlayered / current.name)
    (tmp_path / "notes.txt").write_text("not the cache's")
    lpr = [str(Path(sys.executable).parent / "lpr"), "cache", "--root", str(tmp_path)]

    listed = subprocess.run(lpr, capture_output=True, text=True, check=True).stdout
    rows = {line.split()[0]: line for line in listed.splitlines()[:-1]}
    assert "current" in rows[str(current.parent.parent.relative_to(tmp_path))]
    assert "stale" in rows[str(older.parent.relative_to(tmp_path))] and "stale" in rows[str(unlayered.relative_to(tmp_path))]
    assert "not a cache folder" in rows["notes.txt"]
    assert "3 folder(s)" in listed and "2 stale" in listed and "--prune" in listed
    assert older.exists() and unlayered.exists()  # listing deletes nothing

    pruned = subprocess.run([*lpr, "--prune"], capture_output=True, text=True, check=True).stdout
    assert "deleted 2" in pruned
    assert not older.parent.exists() and not unlayered.exists() and (tmp_path / "notes.txt").exists()
    cache.get(drive, 1)  # the current sample is still read, not prepared again
    assert current.stat().st_mtime_ns == written
