"""Per-point field layouts -> Scan: the facts PointCloud2 and PCD share.

Both formats describe a point as named fields at byte offsets inside a fixed-size record. Decoding views the
raw bytes through a numpy structured dtype that holds only the fields a Scan uses, renamed to their Scan
roles (x, y, z, intensity, ring, time), found by the names real drivers give them.

Rule for per-point time (Scan.time is float32 seconds relative to the header stamp):
- integer fields count nanoseconds (Ouster `t`, Nebula `time_stamp`, Livox `offset_time`);
- float fields count seconds (Velodyne `time`, Hesai `timestamp`), except values beyond 1e12, which can only
  be nanoseconds since the epoch (livox_ros_driver2 `timestamp`, float64 ns);
- a field whose largest value exceeds ABSOLUTE_TIME_AFTER_S (in seconds, after the unit above) holds absolute
  times: the header stamp is subtracted. No sweep lasts 1e6 s, and no absolute stamp is that small.
- a time that is NaN or inf is 0 (the stamp), and times are clipped to +-ABSOLUTE_TIME_AFTER_S, so deskewing and
  odometry waits never meet a value they cannot turn into nanoseconds.
Rings come out as uint16: a NaN, inf or out-of-range ring value (float or integer field) is 0. Intensity is float32
as declared (NaN/inf kept). None of these casts warns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lpr_core.scan import Scan

# The names drivers give each optional Scan field, in order of preference (the first one present is used).
SCAN_FIELD_NAMES: dict[str, tuple[str, ...]] = {
    "intensity": ("intensity", "reflectivity", "i"),
    "ring": ("ring", "channel", "laser_id", "line"),
    "time": ("time", "t", "timestamp", "time_stamp", "offset_time"),
}
SCAN_FIELD_TYPES: dict[str, np.dtype] = {
    "intensity": np.dtype(np.float32),
    "ring": np.dtype(np.uint16),
    "time": np.dtype(np.float32),
}
ABSOLUTE_TIME_AFTER_S = 1e6
FLOAT_TIME_NANOSECONDS_AFTER = 1e12

# Point layouts real drivers publish (little-endian), for building realistic clouds in tests and benchmarks.
DRIVER_LAYOUTS: dict[str, np.dtype] = {
    # velodyne_pointcloud PointXYZIRT (also what LIO-SAM reads)
    "velodyne": np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                          "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                          "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}),
    # ouster-ros PointOS: x, y, z padded to 16 bytes, EIGEN_ALIGN16 record of 48 bytes
    "ouster": np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48}),
    # tier4/nebula PointXYZIRCAEDT (the layout of sensors/velodyne_vlp16.pcd): uint8/uint16/float32 mix
    "nebula": np.dtype({"names": ["x", "y", "z", "intensity", "return_type", "channel", "azimuth", "elevation", "distance",
                                  "time_stamp"],
                        "formats": ["<f4", "<f4", "<f4", "u1", "u1", "<u2", "<f4", "<f4", "<f4", "<u4"],
                        "offsets": [0, 4, 8, 12, 13, 14, 16, 20, 24, 28], "itemsize": 32}),
    # HesaiLidar_General_ROS PointXYZIT: padded xyz, float64 absolute timestamp (s), EIGEN_ALIGN16
    "hesai": np.dtype({"names": ["x", "y", "z", "intensity", "timestamp", "ring"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "<u2"],
                       "offsets": [0, 4, 8, 16, 24, 32], "itemsize": 48}),
    # double-precision clouds (e.g. converted survey data): float64 x, y, z and timestamp (s)
    "float64": np.dtype({"names": ["x", "y", "z", "intensity", "timestamp"],
                         "formats": ["<f8", "<f8", "<f8", "<f4", "<f8"],
                         "offsets": [0, 8, 16, 24, 32], "itemsize": 40}),
    # livox_ros_driver CustomPoint fields, packed (19 bytes, unaligned floats)
    "livox": np.dtype({"names": ["offset_time", "x", "y", "z", "reflectivity", "tag", "line"],
                       "formats": ["<u4", "<f4", "<f4", "<f4", "u1", "u1", "u1"],
                       "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 19}),
    # livox_ros_driver2 PointXyzlt, packed: float64 absolute timestamp in nanoseconds
    "livox2": np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"],
                        "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 26}),
}


@dataclass(frozen=True)
class FieldSpec:
    """One declared field: its name, byte offset in the point record, element type (byte order included), count."""

    name: str
    offset: int
    type: np.dtype
    count: int = 1

    @property
    def nbytes(self) -> int:
        return self.type.itemsize * self.count


def scan_dtype(fields: Sequence[FieldSpec], itemsize: int, error: Callable[[str], Exception]) -> np.dtype:
    """A structured dtype of `itemsize` bytes viewing x, y, z and the first intensity/ring/time field by name.

    Checks every declared field fits in the record; a field the Scan uses must be declared once, with count 1.
    Raises error(message) (a MessageFormatError or FileFormatError) naming the problem.
    """
    by_name: dict[str, list[FieldSpec]] = {}
    for f in fields:
        if f.offset + f.nbytes > itemsize:
            raise error(f"field {f.name!r} (offset {f.offset}, {f.nbytes} bytes) runs past point_step = {itemsize} bytes")
        by_name.setdefault(f.name, []).append(f)
    missing = [axis for axis in "xyz" if axis not in by_name]
    if missing:
        raise error(f"no {'/'.join(missing)} field among the declared fields {[f.name for f in fields]}")
    roles = {axis: axis for axis in "xyz"}
    for role, names in SCAN_FIELD_NAMES.items():
        found = next((name for name in names if name in by_name), None)
        if found is not None:
            roles[role] = found
    names, formats, offsets = [], [], []
    for role, name in roles.items():
        declared = by_name[name]
        if len(declared) > 1:
            raise error(f"field {name!r} is declared {len(declared)} times")
        if declared[0].count != 1:
            raise error(f"field {name!r} has count {declared[0].count}; a {role} field needs exactly one value per point")
        names.append(role)
        formats.append(declared[0].type)
        offsets.append(declared[0].offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})


def records_to_scan(records: np.ndarray, stamp_ns: int, frame_id: str) -> Scan:
    """Structured records (any shape, row-major order kept) under Scan role names -> Scan, NaN/inf points dropped."""
    points = np.empty((*records.shape, 3), dtype=np.float32)
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf: dropped below with NaN/inf
        for i, axis in enumerate("xyz"):
            points[..., i] = records[axis]
    points = points.reshape(-1, 3)
    valid = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])  # 20x faster than .all(axis=1)
    dropped = int(valid.size - np.count_nonzero(valid))
    if dropped:
        points = points[valid]
    optional: dict[str, np.ndarray | None] = {}
    for role, dtype in SCAN_FIELD_TYPES.items():
        if role not in (records.dtype.names or ()):
            optional[role] = None
            continue
        values = np.asarray(records[role]).reshape(-1)
        if dropped:
            values = values[valid]
        if role == "time":
            optional[role] = relative_time_s(values, stamp_ns)
        elif role == "ring":
            optional[role] = ring_values(values)
        else:
            with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes inf, as it should
                optional[role] = values.astype(dtype)
    return Scan(points=points, stamp_ns=int(stamp_ns), frame_id=str(frame_id), dropped_invalid=dropped, **optional)


def ring_values(values: np.ndarray) -> np.ndarray:
    """Ring numbers as uint16; NaN, inf and values outside 0..65535 become 0 (without a cast warning)."""
    if values.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            usable = np.isfinite(values) & (values >= 0) & (values <= np.iinfo(np.uint16).max)
        return np.where(usable, values, 0).astype(np.uint16)
    if not np.can_cast(values.dtype, np.uint16):  # int8, int16, (u)int32, (u)int64: negative or too large is 0
        values = np.where((values >= 0) & (values <= np.iinfo(np.uint16).max), values, 0)
    return values.astype(np.uint16)


def relative_time_s(values: np.ndarray, stamp_ns: int) -> np.ndarray:
    """Per-point times in their field's unit -> float32 seconds relative to the stamp (rule in the module docstring)."""
    finite = np.isfinite(values)
    peak = float(np.max(np.abs(values), initial=0.0, where=finite))
    with np.errstate(over="ignore", invalid="ignore"):
        if values.dtype.kind in "iu":
            if peak * 1e-9 > ABSOLUTE_TIME_AFTER_S and peak <= np.iinfo(np.int64).max:  # exact integer difference
                seconds = (values.astype(np.int64) - int(stamp_ns)) * 1e-9
            elif peak * 1e-9 > ABSOLUTE_TIME_AFTER_S:  # beyond int64: no real stamp, any answer is clipped below
                seconds = (values.astype(np.float64) - float(stamp_ns)) * 1e-9
            else:
                seconds = values * 1e-9
        elif peak > FLOAT_TIME_NANOSECONDS_AFTER:
            seconds = (values.astype(np.float64) - float(stamp_ns)) * 1e-9
        elif peak > ABSOLUTE_TIME_AFTER_S:
            seconds = values.astype(np.float64) - int(stamp_ns) * 1e-9
        else:
            seconds = values.astype(np.float64)
        seconds = np.clip(np.where(finite, seconds, 0.0), -ABSOLUTE_TIME_AFTER_S, ABSOLUTE_TIME_AFTER_S)
    return seconds.astype(np.float32)
