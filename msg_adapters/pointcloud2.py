"""sensor_msgs/PointCloud2 <-> Scan, vectorised through numpy structured dtypes.

Decoding reads any field layout drivers publish (padding, mixed types, FLOAT64 coordinates, big-endian,
organized clouds with row padding) and drops NaN/inf points, counting them in Scan.dropped_invalid.
Encoding writes the velodyne_pointcloud layout: x, y, z, intensity float32, then ring uint16 and time float32
when the Scan has them (what LIO-SAM and most LiDAR pipelines read).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lpr_core.errors import MessageFormatError
from lpr_core.io.point_fields import DRIVER_LAYOUTS, FieldSpec, records_to_scan, scan_dtype
from lpr_core.scan import Scan, stamp_to_ns
from msg_adapters.kit import MessageKit

# sensor_msgs/PointField datatype constants -> numpy element type (byte order added from is_bigendian).
POINTFIELD_TYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_POINTFIELD_DATATYPE = {numpy_type: code for code, numpy_type in POINTFIELD_TYPES.items()}


def pointcloud2_to_scan(msg: Any) -> Scan:
    """PointCloud2 (rclpy or rosbags) -> Scan. An empty cloud gives an empty Scan; malformed ones raise MessageFormatError."""
    stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    if int(msg.width) * int(msg.height) == 0:
        return Scan(points=np.empty((0, 3), dtype=np.float32), stamp_ns=stamp_ns, frame_id=str(msg.header.frame_id))
    dtype = scan_dtype(_field_specs(msg), int(msg.point_step), MessageFormatError)
    return records_to_scan(_records(msg, dtype), stamp_ns, msg.header.frame_id)


def scan_to_pointcloud2(scan: Scan, kit: MessageKit) -> Any:
    """Scan -> PointCloud2 (height 1, little-endian): x, y, z, intensity float32 (zeros when the Scan has none),
    ring uint16 and time float32 when the Scan has them."""
    velodyne = DRIVER_LAYOUTS["velodyne"]
    present = [name for name in velodyne.names if name in ("x", "y", "z", "intensity") or getattr(scan, name) is not None]
    records = np.zeros(len(scan), dtype=np.dtype([(name, velodyne[name]) for name in present]))  # packed, as the driver does
    for i, axis in enumerate("xyz"):
        records[axis] = scan.points[:, i]
    for role in ("intensity", "ring", "time"):
        if getattr(scan, role) is not None:
            records[role] = getattr(scan, role)
    return records_to_pointcloud2(records, kit, scan.stamp_ns, scan.frame_id)


def records_to_pointcloud2(records: np.ndarray, kit: MessageKit, stamp_ns: int, frame_id: str,
                           is_bigendian: bool = False) -> Any:
    """A structured array (N points, or H x W for an organized cloud) -> PointCloud2 with one PointField per field.

    Field names, offsets and the point step come from the dtype; is_dense is true when every x, y, z is finite.
    """
    if records.dtype.names is None or records.ndim not in (1, 2):
        raise MessageFormatError(f"expected a structured array of N or H x W points, got dtype {records.dtype} "
                                 f"with shape {records.shape}")
    height, width = (1, records.shape[0]) if records.ndim == 1 else records.shape
    fields = []
    for name in records.dtype.names:
        field_type, offset = records.dtype.fields[name][:2]
        numpy_type = f"{field_type.base.kind}{field_type.base.itemsize}"
        if numpy_type not in _POINTFIELD_DATATYPE:
            raise MessageFormatError(f"field {name!r} has type {field_type.base}, which PointField cannot express")
        fields.append(kit.new("sensor_msgs/msg/PointField", name=name, offset=offset,
                              datatype=_POINTFIELD_DATATYPE[numpy_type], count=max(1, int(np.prod(field_type.shape)))))
    names = records.dtype.names
    is_dense = all(bool(np.isfinite(records[axis]).all()) for axis in "xyz" if axis in names)
    ordered = records.astype(records.dtype.newbyteorder(">" if is_bigendian else "<"), copy=False)
    point_step = records.dtype.itemsize
    return kit.new(
        "sensor_msgs/msg/PointCloud2", header=kit.header(stamp_ns, frame_id), height=height, width=width, fields=fields,
        is_bigendian=bool(is_bigendian), point_step=point_step, row_step=point_step * width,
        data=kit.uint8_array(np.ascontiguousarray(ordered).tobytes()), is_dense=is_dense,
    )


def _field_specs(msg: Any) -> list[FieldSpec]:
    byte_order = ">" if msg.is_bigendian else "<"
    specs = []
    for f in msg.fields:
        numpy_type = POINTFIELD_TYPES.get(int(f.datatype))
        if numpy_type is None:
            raise MessageFormatError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype} "
                                     f"(PointField defines 1..8, INT8..FLOAT64)")
        specs.append(FieldSpec(str(f.name), int(f.offset), np.dtype(byte_order + numpy_type), int(f.count)))
    return specs


def _records(msg: Any, dtype: np.dtype) -> np.ndarray:
    """A height x width view of msg.data, rows row_step apart (row_step only matters between rows, so height 1 ignores it)."""
    height, width, point_step = int(msg.height), int(msg.width), int(msg.point_step)
    row_step = int(msg.row_step) if height > 1 else width * point_step
    if row_step < width * point_step:
        raise MessageFormatError(f"PointCloud2 row_step {row_step} is smaller than width x point_step = "
                                 f"{width} x {point_step} = {width * point_step}")
    data = np.frombuffer(msg.data, dtype=np.uint8)  # rclpy array.array('B') and rosbags ndarray alike, no copy
    if data.size < row_step * height:
        needs = f"row_step x height = {row_step} x {height}" if height > 1 else f"width x point_step = {width} x {point_step}"
        raise MessageFormatError(f"PointCloud2 data has {data.size} bytes, fewer than {needs} = {row_step * height}")
    return np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))
