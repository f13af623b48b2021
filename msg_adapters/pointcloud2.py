"""sensor_msgs/PointCloud2 <-> Scan, vectorised through numpy structured dtypes.

Decoding reads any field layout drivers publish (padding, mixed types, FLOAT64 coordinates, big-endian,
organized clouds with row padding) and drops NaN/inf points, counting them in Scan.dropped_invalid. Whatever a
message declares (negative or huge sizes, offsets or counts, data shorter or longer than declared), decoding either
succeeds or raises MessageFormatError naming the problem; sizes are checked before anything is allocated.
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


UINT32_MAX = 2**32 - 1  # PointCloud2's sizes and PointField's offset and count are uint32
MAX_POINT_STEP = 2**31 - 1  # numpy's largest record


def pointcloud2_to_scan(msg: Any) -> Scan:
    """PointCloud2 (rclpy or rosbags) -> Scan. An empty cloud gives an empty Scan; malformed ones raise MessageFormatError."""
    sec = _uint(msg.header.stamp, "sec", "header.stamp.sec", signed=True)
    stamp_ns = stamp_to_ns(sec, _uint(msg.header.stamp, "nanosec", "header.stamp.nanosec"))
    if stamp_ns < 0:  # ROS time starts at 0 (rclcpp::Time refuses less); keyframe stamps and seeds assume it
        raise MessageFormatError(f"PointCloud2 header.stamp is negative ({sec} s)")
    height, width = _uint(msg, "height"), _uint(msg, "width")
    if width * height == 0:
        return Scan(points=np.empty((0, 3), dtype=np.float32), stamp_ns=stamp_ns, frame_id=str(msg.header.frame_id))
    specs = _field_specs(msg)
    point_step = _uint(msg, "point_step")
    if point_step == 0 or point_step > MAX_POINT_STEP:
        raise MessageFormatError(f"PointCloud2 point_step {point_step} is not a record size (1 to {MAX_POINT_STEP} bytes)")
    data = _data(msg)
    row_step = _row_step(msg, height, width, point_step, data.size)
    dtype = scan_dtype(specs, point_step, MessageFormatError)
    records = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))
    return records_to_scan(records, stamp_ns, msg.header.frame_id)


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


def _uint(obj: Any, name: str, what: str | None = None, signed: bool = False) -> int:
    """obj.name as an int within its message type's range (uint32, or int32 when signed), or MessageFormatError."""
    what = what or f"PointCloud2 {name}"
    value = getattr(obj, name)
    low, high = (-(2**31), 2**31 - 1) if signed else (0, UINT32_MAX)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= int(value) <= high:
        raise MessageFormatError(f"{what} must be an integer from {low} to {high}, not {value!r}")
    return int(value)


def _field_specs(msg: Any) -> list[FieldSpec]:
    byte_order = ">" if msg.is_bigendian else "<"
    specs = []
    for f in msg.fields:
        what = f"PointCloud2 field {f.name!r}"
        datatype = _uint(f, "datatype", f"{what} datatype")
        numpy_type = POINTFIELD_TYPES.get(datatype)
        if numpy_type is None:
            raise MessageFormatError(f"{what} has unknown datatype {f.datatype} (PointField defines 1..8, INT8..FLOAT64)")
        specs.append(FieldSpec(str(f.name), _uint(f, "offset", f"{what} offset"), np.dtype(byte_order + numpy_type),
                               _uint(f, "count", f"{what} count")))
    return specs


def _data(msg: Any) -> np.ndarray:
    """msg.data as uint8, without a copy for rclpy's array.array('B') and rosbags' ndarray alike."""
    try:
        data = np.frombuffer(msg.data, dtype=np.uint8)
    except (TypeError, ValueError, BufferError):
        try:
            data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
        except (TypeError, ValueError, OverflowError) as exc:
            raise MessageFormatError(f"PointCloud2 data is not a byte sequence ({type(msg.data).__name__})") from exc
    return data


def _row_step(msg: Any, height: int, width: int, point_step: int, size: int) -> int:
    """The row stride of msg's height x width records (row_step only matters between rows, so height 1 ignores it),
    after checking the data holds them."""
    row_step = _uint(msg, "row_step") if height > 1 else width * point_step
    if row_step < width * point_step:
        raise MessageFormatError(f"PointCloud2 row_step {row_step} is smaller than width x point_step = "
                                 f"{width} x {point_step} = {width * point_step}")
    if size < row_step * height:
        needs = f"row_step x height = {row_step} x {height}" if height > 1 else f"width x point_step = {width} x {point_step}"
        raise MessageFormatError(f"PointCloud2 data has {size} bytes, fewer than {needs} = {row_step * height}")
    return row_step
