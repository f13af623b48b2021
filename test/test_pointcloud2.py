"""PointCloud2 <-> Scan on real rclpy and rosbags messages, with the field layouts real drivers publish."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2

from lpr_core.errors import MessageFormatError
from lpr_core.io.point_fields import DRIVER_LAYOUTS
from lpr_core.scan import Scan
from lpr_ros.messages import rclpy_kit
from msg_adapters.kit import MessageKit, rosbags_kit
from msg_adapters.pointcloud2 import pointcloud2_to_scan, records_to_pointcloud2, scan_to_pointcloud2

STAMP_NS = 1_700_000_000_123_456_789
FLOAT32, UINT16 = 7, 4


@pytest.fixture(params=["rclpy", "rosbags"])
def kit(request: pytest.FixtureRequest) -> MessageKit:
    return rclpy_kit() if request.param == "rclpy" else rosbags_kit()


@pytest.fixture
def kitti(real_data: Path) -> np.ndarray:
    """KITTI object frame 000000 as N x 4 float32 (x, y, z, reflectance), read directly from the file."""
    return np.fromfile(real_data / "kitti_object" / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)


def make_cloud(kit: MessageKit, fields: list[tuple[str, int, int, int]], point_step: int, data: bytes, width: int,
               height: int = 1, row_step: int | None = None, is_bigendian: bool = False) -> object:
    """A PointCloud2 built field by field, so tests can declare anything a publisher might."""
    return kit.new(
        "sensor_msgs/msg/PointCloud2", header=kit.header(STAMP_NS, "lidar"), height=height, width=width,
        fields=[kit.new("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=is_bigendian, point_step=point_step, row_step=width * point_step if row_step is None else row_step,
        data=kit.uint8_array(data), is_dense=True,
    )


# How each driver writes a point's relative time t (s) given the header stamp s0 (ns): its intensity, ring and time
# fields, and the time value it stores.
CONVENTIONS = {
    "velodyne": ("intensity", "ring", "time", lambda t, s0: t),
    "ouster": ("intensity", "ring", "t", lambda t, s0: np.round(t * 1e9)),
    "nebula": ("intensity", "channel", "time_stamp", lambda t, s0: np.round(t * 1e9)),
    "hesai": ("intensity", "ring", "timestamp", lambda t, s0: s0 * 1e-9 + t),
    "float64": ("intensity", None, "timestamp", lambda t, s0: s0 * 1e-9 + t),
    "livox": ("reflectivity", "line", "offset_time", lambda t, s0: np.round(t * 1e9)),
    "livox2": ("intensity", "line", "timestamp", lambda t, s0: s0 + t * 1e9),
}


def driver_records(layout: str, xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, rel_time: np.ndarray) -> np.ndarray:
    """Records in a driver's layout holding the given values; every other field gets arbitrary bytes."""
    dtype = DRIVER_LAYOUTS[layout]
    records = np.frombuffer(np.random.default_rng(1).bytes(len(xyz) * dtype.itemsize), dtype=dtype).copy()
    intensity_field, ring_field, time_field, write_time = CONVENTIONS[layout]
    for i, axis in enumerate("xyz"):
        records[axis] = xyz[:, i]
    records[intensity_field] = intensity
    if ring_field:
        records[ring_field] = ring
    records[time_field] = write_time(rel_time, STAMP_NS)
    return records


def test_the_convention_table_covers_every_driver_layout() -> None:
    assert set(CONVENTIONS) == set(DRIVER_LAYOUTS)


@pytest.mark.parametrize("layout", sorted(DRIVER_LAYOUTS))
def test_driver_layouts_decode_to_the_values_the_driver_wrote(layout: str, kit: MessageKit, kitti: np.ndarray) -> None:
    xyz = kitti[:, :3].astype(np.float64) + 1e-9  # float64 layouts keep what float32 cannot; the Scan rounds it
    intensity = np.round(kitti[:, 3] * 255)
    ring = np.arange(len(xyz)) % 64
    rel_time = np.linspace(0.0, 0.1, len(xyz), endpoint=False)
    msg = records_to_pointcloud2(driver_records(layout, xyz, intensity, ring, rel_time), kit, STAMP_NS, "lidar")
    assert msg.point_step == DRIVER_LAYOUTS[layout].itemsize

    scan = pointcloud2_to_scan(msg)

    assert len(scan) == len(xyz) and scan.dropped_invalid == 0
    assert scan.stamp_ns == STAMP_NS and scan.frame_id == "lidar"
    np.testing.assert_array_equal(scan.points, xyz.astype(np.float32))
    assert scan.intensity.dtype == np.float32
    np.testing.assert_array_equal(scan.intensity, intensity.astype(np.float32))
    if CONVENTIONS[layout][1]:
        assert scan.ring.dtype == np.uint16
        np.testing.assert_array_equal(scan.ring, ring)
    else:
        assert scan.ring is None
    assert scan.time.dtype == np.float32
    np.testing.assert_allclose(scan.time, rel_time, rtol=0, atol=1e-6)


def test_hand_packed_velodyne_points_decode(kit: MessageKit) -> None:
    points = [(1.5, -2.25, 0.125, 17.0, 3, 0.0125), (-40.0, 12.5, -1.75, 255.0, 15, 0.099)]
    data = b"".join(struct.pack("<ffffHf", *p) for p in points)
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1), ("intensity", 12, FLOAT32, 1),
              ("ring", 16, UINT16, 1), ("time", 18, FLOAT32, 1)]
    scan = pointcloud2_to_scan(make_cloud(kit, fields, 22, data, width=2))
    np.testing.assert_array_equal(scan.points, np.array([p[:3] for p in points], dtype=np.float32))
    np.testing.assert_array_equal(scan.intensity, [17.0, 255.0])
    np.testing.assert_array_equal(scan.ring, [3, 15])
    np.testing.assert_array_equal(scan.time, np.array([0.0125, 0.099], dtype=np.float32))


def test_big_endian_cloud_decodes_like_little_endian(kit: MessageKit, kitti: np.ndarray) -> None:
    hand_packed = make_cloud(kit, [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)], 12,
                             struct.pack(">fff", 1.5, -2.0, 3.25), width=1, is_bigendian=True)
    np.testing.assert_array_equal(pointcloud2_to_scan(hand_packed).points, [[1.5, -2.0, 3.25]])

    records = driver_records("ouster", kitti[:, :3], kitti[:, 3], np.zeros(len(kitti)), np.zeros(len(kitti)))
    little = records_to_pointcloud2(records, kit, STAMP_NS, "os")
    big = records_to_pointcloud2(records, kit, STAMP_NS, "os", is_bigendian=True)
    assert big.is_bigendian and bytes(big.data) != bytes(little.data)
    a, b = pointcloud2_to_scan(little), pointcloud2_to_scan(big)
    np.testing.assert_array_equal(b.points, kitti[:, :3])
    np.testing.assert_array_equal(b.points, a.points)
    np.testing.assert_array_equal(b.intensity, a.intensity)


def test_organized_cloud_with_row_padding_decodes_row_major(kit: MessageKit, kitti: np.ndarray) -> None:
    height, width, pad = 64, 128, 16
    source = kitti[: height * width]
    records = driver_records("ouster", source[:, :3], source[:, 3], np.arange(len(source)) // width,
                             np.tile(np.linspace(0, 0.1, width), height)).reshape(height, width)
    organized = records_to_pointcloud2(records, kit, STAMP_NS, "os")
    assert (organized.height, organized.width, organized.row_step) == (height, width, width * 48)
    rows = np.frombuffer(bytes(organized.data), dtype=np.uint8).reshape(height, width * 48)
    padded = np.pad(rows, ((0, 0), (0, pad)), constant_values=0xEE).tobytes()
    fields = [(f.name, f.offset, f.datatype, f.count) for f in organized.fields]
    msg = make_cloud(kit, fields, 48, padded, width=width, height=height, row_step=width * 48 + pad)

    scan = pointcloud2_to_scan(msg)

    np.testing.assert_array_equal(scan.points, source[:, :3])
    np.testing.assert_array_equal(scan.ring, np.arange(len(source)) // width)
    np.testing.assert_allclose(scan.time, np.tile(np.linspace(0, 0.1, width), height), atol=1e-6)


def test_not_dense_cloud_drops_and_counts_nan_and_inf_points(kit: MessageKit, kitti: np.ndarray) -> None:
    xyz = kitti[:, :3].copy()
    bad = np.zeros(len(xyz), dtype=bool)
    bad[::7] = True
    xyz[::7][::3, 0] = np.nan
    xyz[::7][1::3, 1] = np.inf
    xyz[::7][2::3, 2] = -np.inf
    rel_time = np.linspace(0, 0.1, len(xyz))
    msg = records_to_pointcloud2(driver_records("ouster", xyz, kitti[:, 3], np.zeros(len(xyz)), rel_time), kit, STAMP_NS, "os")
    assert not msg.is_dense

    scan = pointcloud2_to_scan(msg)

    assert scan.dropped_invalid == bad.sum() and len(scan) == len(xyz) - bad.sum()
    np.testing.assert_array_equal(scan.points, xyz[~bad])
    np.testing.assert_array_equal(scan.intensity, kitti[~bad, 3])
    np.testing.assert_allclose(scan.time, rel_time[~bad], atol=1e-6)


def test_kitti_scan_round_trips_exactly(kit: MessageKit, kitti: np.ndarray) -> None:
    n = len(kitti)
    scan = Scan(points=kitti[:, :3].copy(), stamp_ns=STAMP_NS, frame_id="velodyne", intensity=kitti[:, 3].copy(),
                ring=(np.arange(n) % 64).astype(np.uint16), time=np.linspace(0, 0.1, n, dtype=np.float32))
    msg = scan_to_pointcloud2(scan, kit)

    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32), ("ring", 16, UINT16),
        ("time", 18, FLOAT32)]
    assert (msg.height, msg.width, msg.point_step, msg.is_bigendian, msg.is_dense) == (1, n, 22, False, True)
    back = pointcloud2_to_scan(msg)
    assert (back.stamp_ns, back.frame_id) == (STAMP_NS, "velodyne")
    for name in ("points", "intensity", "ring", "time"):
        assert getattr(back, name).dtype == getattr(scan, name).dtype
        np.testing.assert_array_equal(getattr(back, name), getattr(scan, name))


def test_scan_without_optional_fields_encodes_xyz_and_zero_intensity(kit: MessageKit) -> None:
    points = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype=np.float32)
    msg = scan_to_pointcloud2(Scan(points=points, stamp_ns=5, frame_id="f"), kit)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"] and msg.point_step == 16
    back = pointcloud2_to_scan(msg)
    np.testing.assert_array_equal(back.points, points)
    np.testing.assert_array_equal(back.intensity, [0.0, 0.0])
    assert back.ring is None and back.time is None


def test_rosbags_serialized_cloud_decodes_like_the_rclpy_one(kitti: np.ndarray) -> None:
    typestore = get_typestore(Stores.ROS2_JAZZY)
    records = driver_records("nebula", kitti[:, :3], np.round(kitti[:, 3] * 255), np.arange(len(kitti)) % 32,
                             np.linspace(0, 0.1, len(kitti)))
    from_rclpy = records_to_pointcloud2(records, rclpy_kit(), STAMP_NS, "hesai")
    from_rosbags = records_to_pointcloud2(records, rosbags_kit(), STAMP_NS, "hesai")

    rosbags_read = typestore.deserialize_cdr(serialize_message(from_rclpy), "sensor_msgs/msg/PointCloud2")
    rclpy_read = deserialize_message(bytes(typestore.serialize_cdr(from_rosbags, "sensor_msgs/msg/PointCloud2")), PointCloud2)

    expected = pointcloud2_to_scan(from_rclpy)
    for decoded in (pointcloud2_to_scan(rosbags_read), pointcloud2_to_scan(rclpy_read), pointcloud2_to_scan(from_rosbags)):
        assert (decoded.stamp_ns, decoded.frame_id) == (STAMP_NS, "hesai")
        for name in ("points", "intensity", "ring", "time"):
            np.testing.assert_array_equal(getattr(decoded, name), getattr(expected, name))


def test_empty_cloud_decodes_to_an_empty_scan(kit: MessageKit) -> None:
    for fields in ([], [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]):
        scan = pointcloud2_to_scan(make_cloud(kit, fields, 12, b"", width=0))
        assert len(scan) == 0 and scan.points.shape == (0, 3) and scan.stamp_ns == STAMP_NS
    empty = scan_to_pointcloud2(Scan(points=np.empty((0, 3), dtype=np.float32), stamp_ns=STAMP_NS), kit)
    assert empty.width == 0 and len(pointcloud2_to_scan(empty)) == 0


def test_msg_adapters_import_without_rclpy() -> None:
    code = ("import sys, msg_adapters, lpr_core.io.readers, lpr_core.io.point_fields; "
            "sys.exit('rclpy' in sys.modules or any(m.startswith('sensor_msgs') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], check=False).returncode == 0


def test_unused_fields_may_repeat_or_have_counts(kit: MessageKit) -> None:
    # PCL pads with fields named "_"; a normal can be one field with count 3. Neither is read, neither is refused.
    data = struct.pack("<fffIfffI", 1.0, 2.0, 3.0, 0, 0.1, 0.2, 0.3, 0)
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1), ("_", 12, FLOAT32, 1),
              ("normal", 16, FLOAT32, 3), ("_", 28, FLOAT32, 1)]
    scan = pointcloud2_to_scan(make_cloud(kit, fields, 32, data, width=1))
    np.testing.assert_array_equal(scan.points, [[1.0, 2.0, 3.0]])
    assert scan.intensity is None


XYZI = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1), ("intensity", 12, FLOAT32, 1)]
FOUR_POINTS = np.arange(16, dtype="<f4").tobytes()
MALFORMED = {
    "missing z": (dict(fields=XYZI[:2], point_step=16), r"no z field"),
    "data shorter than width x point_step": (dict(data=FOUR_POINTS[:-1]), r"63 bytes, fewer than width x point_step = 4 x 16"),
    "field running past point_step": (dict(point_step=14, data=FOUR_POINTS[:56]), r"'intensity'.*runs past point_step = 14"),
    "unknown datatype": (dict(fields=[("x", 0, 9, 1), *XYZI[1:]]), r"'x' has unknown datatype 9"),
    "row_step shorter than a row": (dict(width=2, height=2, row_step=31), r"row_step 31 is smaller than width x point_step"),
    "data shorter than row_step x height": (dict(width=2, height=2, row_step=40), r"fewer than row_step x height = 40 x 2"),
    "x with count 3": (dict(fields=[("x", 0, FLOAT32, 3), *XYZI[1:]]), r"'x' has count 3"),
    "duplicate y": (dict(fields=[*XYZI, ("y", 12, FLOAT32, 1)]), r"'y' is declared 2 times"),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_cloud_raises_message_format_error_naming_the_problem(case: str, kit: MessageKit) -> None:
    changes, message = MALFORMED[case]
    cloud = dict(fields=XYZI, point_step=16, data=FOUR_POINTS, width=4) | changes
    with pytest.raises(MessageFormatError, match=message):
        pointcloud2_to_scan(make_cloud(kit, **cloud))
