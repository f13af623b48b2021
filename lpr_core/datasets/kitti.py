"""A KITTI odometry sequence folder (`velodyne/*.bin`, `poses.txt`, `times.txt`, `calib.txt` [, `image_2/*.png`]),
or the `sequences/` folder above several of them (one PlaceSequence each).

Poses: `poses.txt` holds the left camera's pose (3x4, in camera 0's frame at frame 0) for every frame of the
sequence, `calib.txt`'s Tr takes LiDAR points into camera 0. The LiDAR poses are Tr^-1 @ P @ Tr: the frame of the
first LiDAR pose, z up. A calib.txt without Tr (the shared mini copies have P0-P3 only) gets the nominal
camera-from-LiDAR axis swap with no lever arm instead, i.e. the camera's positions: the distances between
positions (what labels places) then differ from the LiDAR's by at most twice the LiDAR-camera offset (0.27 m on
KITTI's car; 0 between scans of equal heading, 0.55 m between opposite ones), and the frame is turned by
Tr's residual rotation (under a degree), which no distance sees.
A sequence folder without poses.txt looks for the odometry benchmark's `../../poses/<seq>.txt`.

Only the frames whose .bin exists are in the sequence (each keeps its row of poses.txt and times.txt); stamps are
times.txt's seconds, else 0.1 s per frame. Each sequence is its own group: two KITTI sequences share no place.
Scans carry camera 2's image (for camera models) where `image_2/<frame>.png` exists and calib.txt has Tr.
Options: `camera` (default true: attach image_2 frames when present).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.datasets.pcd_folder import read_times_ns
from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.io.readers import kitti_camera, read_kitti_bin, read_kitti_calib, read_kitti_poses
from lpr_core.scan import CameraFrame, Scan

FRAME_ID = "velodyne"
SWEEP_S = 0.1
OPTIONS = ("camera",)
# Nominal Tr without the lever arm: camera x = -LiDAR y, camera y = -LiDAR z, camera z = LiDAR x.
NOMINAL_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _is_sequence(path: Path) -> bool:
    velodyne = path / "velodyne"
    return velodyne.is_dir() and any(velodyne.glob("*.bin"))


def _sequence_folders(path: Path) -> list[Path]:
    """The sequence folders a spec names: itself, or its subfolders that are sequences (sorted)."""
    if _is_sequence(path):
        return [path]
    return sorted(p for p in path.iterdir() if p.is_dir() and _is_sequence(p)) if path.is_dir() else []


def matches(spec: str) -> bool:
    return bool(_sequence_folders(Path(spec)))


def lidar_extrinsic(calib: dict[str, np.ndarray]) -> tuple[np.ndarray, bool]:
    """(4x4 Tr: LiDAR -> camera 0, whether it came from the calibration rather than the nominal axis swap)."""
    tr = calib.get("Tr", calib.get("Tr_velo_to_cam"))
    if tr is None:
        return NOMINAL_TR.copy(), False
    if tr.shape != (3, 4):
        raise FileFormatError(f"calibration entry Tr has shape {tr.shape}, expected 3x4")
    return np.vstack([tr, [0.0, 0.0, 0.0, 1.0]]), True


def camera_to_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """KITTI camera-0 poses (N x 4 x 4) -> LiDAR poses in the frame of the first LiDAR pose: Tr^-1 @ P @ Tr."""
    return np.linalg.inv(tr)[None] @ camera_poses @ tr[None]


class KittiSequence(PlaceSequence):
    """The frames of one KITTI odometry sequence whose velodyne .bin files exist."""

    def __init__(self, folder: Path, camera: bool = True) -> None:
        self.folder = folder
        files = sorted((folder / "velodyne").glob("*.bin"))
        try:
            self.frames = np.array([int(f.stem) for f in files], dtype=np.int64)
        except ValueError as exc:
            raise FileFormatError(f"{folder / 'velodyne'}: KITTI scans are named by frame number (000000.bin): {exc}") from exc
        self.files = files
        poses_path = folder / "poses.txt"
        if not poses_path.is_file():
            poses_path = folder.parent.parent / "poses" / f"{folder.name}.txt"
        if not poses_path.is_file():
            raise FileFormatError(f"{folder}: no poses.txt (nor {poses_path}); KITTI's test sequences 11-21 have no "
                                  "ground truth, so they cannot label places")
        camera_poses = read_kitti_poses(poses_path)
        if self.frames.max() >= len(camera_poses):
            raise FileFormatError(f"{poses_path} has {len(camera_poses)} poses but {folder / 'velodyne'} holds frame "
                                  f"{int(self.frames.max())}")
        calib_path = folder / "calib.txt"
        self.calib = read_kitti_calib(calib_path) if calib_path.is_file() else {}
        self.tr, self.calibrated = lidar_extrinsic(self.calib)
        self.poses = camera_to_lidar_poses(camera_poses[self.frames], self.tr)
        times_path = folder / "times.txt"
        if times_path.is_file():
            times = read_times_ns(times_path)
            if len(times) < len(camera_poses):
                raise FileFormatError(f"{times_path} has {len(times)} stamps for {len(camera_poses)} poses")
            self.stamps_ns = times[self.frames]
        else:
            self.stamps_ns = self.frames * round(SWEEP_S * 1e9)
        self.name = f"kitti:{folder.resolve()}#{len(files)}"  # the prepared cache's key: unique per folder and frame set
        self.group = f"kitti:{folder.resolve()}"
        self.image_dir = folder / "image_2"
        self.has_camera = bool(camera and self.calibrated and "P2" in self.calib and self.image_dir.is_dir())
        if self.has_camera:
            self.K, self.T_cam_lidar = kitti_camera(self.calib, "P2")

    def scan(self, i: int) -> Scan:
        scan = read_kitti_bin(self.files[i])
        stamp = int(self.stamps_ns[i])
        camera = self._camera(i, stamp) if self.has_camera else None
        return dataclasses.replace(scan, stamp_ns=stamp, frame_id=FRAME_ID, camera=camera)

    def _camera(self, i: int, stamp_ns: int) -> CameraFrame:
        from PIL import Image

        path = self.image_dir / f"{self.files[i].stem}.png"
        try:
            with Image.open(path) as image:
                rgb = np.asarray(image.convert("RGB"))
        except OSError as exc:
            raise FileFormatError(f"cannot read camera image {path}: {exc}") from exc
        return CameraFrame(rgb, self.K, np.zeros(5), self.T_cam_lidar, stamp_ns)


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    if poses != "gt":
        raise ConfigError(f"{spec}: KITTI sequences carry ground truth (poses.txt); --poses {poses} applies to bags")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown kitti option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    camera = bool(options.get("camera", True))
    return [KittiSequence(folder, camera) for folder in _sequence_folders(Path(spec))]
