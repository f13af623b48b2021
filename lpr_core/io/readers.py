"""Readers for the LiDAR and calibration files of public datasets; every failure is a FileFormatError naming the file.

Scans: KITTI .bin (float32 x, y, z, reflectance), NCLT .bin (packed uint16 x, y, z, uint8 intensity, ring),
PCD (ascii, binary, binary_compressed; any field sizes, types and counts). Calibration: KITTI calib files
(object benchmark and odometry) and KITTI poses.txt. Scans read from files have stamp 0 unless the file name
says otherwise (NCLT names scans by their microsecond timestamp) and an empty frame_id.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lpr_core.errors import FileFormatError
from lpr_core.geometry import make_pose
from lpr_core.io.point_fields import FieldSpec, records_to_scan, scan_dtype
from lpr_core.scan import Scan

KITTI_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
NCLT_POINT = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("intensity", "u1"), ("ring", "u1")])
NCLT_SCALE, NCLT_OFFSET = 0.005, -100.0  # metres = raw * scale + offset
PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", **{(kind, size): f"{kind.lower()}{size}" for kind in "UI" for size in (1, 2, 4, 8)}}
PCD_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
CALIB_SHAPES = {12: (3, 4), 9: (3, 3)}  # KITTI calib entries by value count: P*, Tr* are 3x4, R0_rect is 3x3


def read_scan_file(path: str | Path, bin_format: str = "kitti") -> Scan:
    """A scan file -> Scan, by extension: .pcd, or .bin as KITTI (bin_format='kitti') or NCLT (bin_format='nclt')."""
    path = Path(path)
    bin_readers = {"kitti": read_kitti_bin, "nclt": read_nclt_bin}
    if path.suffix.lower() == ".pcd":
        return read_pcd(path)
    if path.suffix.lower() == ".bin":
        if bin_format not in bin_readers:
            raise FileFormatError(f"unknown .bin format {bin_format!r}; choose from {', '.join(bin_readers)}")
        return bin_readers[bin_format](path)
    raise FileFormatError(f"{path}: not a scan file this package reads (.bin or .pcd)")


def read_kitti_bin(path: str | Path) -> Scan:
    """KITTI velodyne .bin: float32 x, y, z, reflectance per point."""
    records = np.frombuffer(_read_points_file(path, KITTI_POINT, "KITTI .bin"), dtype=KITTI_POINT)
    return records_to_scan(records, 0, "")


def read_nclt_bin(path: str | Path) -> Scan:
    """NCLT velodyne_sync .bin: uint16 x, y, z (0.005 m from -100 m), uint8 intensity, uint8 ring; stamp from the name (us)."""
    path = Path(path)
    records = np.frombuffer(_read_points_file(path, NCLT_POINT, "NCLT .bin"), dtype=NCLT_POINT)
    xyz = np.stack([records["x"], records["y"], records["z"]], axis=1)
    return Scan(
        points=(xyz * NCLT_SCALE + NCLT_OFFSET).astype(np.float32),
        stamp_ns=int(path.stem) * 1000 if path.stem.isdigit() else 0,
        intensity=records["intensity"].astype(np.float32),
        ring=records["ring"].astype(np.uint16),
    )


def read_pcd(path: str | Path) -> Scan:
    """PCD v0.7 (ascii, binary or binary_compressed) -> Scan; fields found by name as in PointCloud2, VIEWPOINT ignored."""
    path = Path(path)
    raw = _read_bytes(path)
    header, body_start = _pcd_header(raw, path)
    specs, itemsize = _pcd_fields(header, path)
    n = _pcd_point_count(header, path)
    dtype = scan_dtype(specs, itemsize, lambda message: FileFormatError(f"{path}: {message}"))
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    if kind == "binary":
        if len(raw) - body_start < n * itemsize:
            raise FileFormatError(f"{path}: binary data has {len(raw) - body_start} bytes, fewer than "
                                  f"{n} points x {itemsize} bytes (truncated?)")
        return records_to_scan(np.frombuffer(raw, dtype=dtype, count=n, offset=body_start), 0, "")
    if kind == "ascii":
        blocks = _pcd_ascii_blocks(raw[body_start:], specs, n, path)
    elif kind == "binary_compressed":
        blocks = _pcd_compressed_blocks(raw[body_start:], specs, n, itemsize, path)
    else:
        raise FileFormatError(f"{path}: unknown PCD DATA kind {kind!r} (ascii, binary or binary_compressed)")
    return records_to_scan(_interleave(blocks, specs, itemsize, n).view(dtype).reshape(-1), 0, "")


def read_kitti_calib(path: str | Path) -> dict[str, np.ndarray]:
    """KITTI calibration (object calib/*.txt: P0-P3, R0_rect, Tr_velo_to_cam, ...; odometry calib.txt: P0-P3 [, Tr]).

    Returns name -> matrix: 12 values as 3x4, 9 values as 3x3, any other count as a vector.
    """
    path = Path(path)
    calib = {}
    for lineno, line in enumerate(_read_bytes(path).decode("utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        name, colon, text = line.partition(":")
        try:
            values = np.array(text.split(), dtype=np.float64)
        except ValueError:
            values = np.empty(0)
        if not colon or values.size == 0:
            raise FileFormatError(f"{path}:{lineno}: expected 'NAME: numbers', got {line[:60]!r}")
        calib[name.strip()] = values.reshape(CALIB_SHAPES.get(values.size, (values.size,)))
    if not calib:
        raise FileFormatError(f"{path}: no calibration entries")
    return calib


def kitti_camera(calib: dict[str, np.ndarray], projection: str = "P2") -> tuple[np.ndarray, np.ndarray]:
    """(K 3x3, T_cam_lidar 4x4) of a KITTI camera such that K @ (T_cam_lidar @ X)[:3] = P2 @ R0_rect @ Tr_velo_to_cam @ X.

    The camera's offset from the rectified reference camera (P2[:, 3] = K t) goes into T_cam_lidar. Reads the
    object calib (Tr_velo_to_cam, R0_rect) or an odometry calib with Tr (already rectified).
    """
    P = calib.get(projection)
    velo_to_cam = calib.get("Tr_velo_to_cam", calib.get("Tr"))
    if P is None or P.shape != (3, 4):
        raise FileFormatError(f"calibration has no 3x4 {projection}; entries: {', '.join(calib)}")
    if velo_to_cam is None or velo_to_cam.shape != (3, 4):
        raise FileFormatError(f"calibration has no 3x4 Tr_velo_to_cam (or Tr) placing the LiDAR; entries: {', '.join(calib)}")
    K = P[:, :3].copy()
    camera_offset = make_pose(np.eye(3), np.linalg.solve(K, P[:, 3]))
    rectify = make_pose(calib.get("R0_rect", np.eye(3)), np.zeros(3))
    return K, camera_offset @ rectify @ np.vstack([velo_to_cam, [0.0, 0.0, 0.0, 1.0]])


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI poses.txt (one row-major 3x4 pose per line) -> N x 4 x 4."""
    path = Path(path)
    text = _read_bytes(path).decode("utf-8", errors="replace")
    try:
        rows = np.loadtxt(text.splitlines(), dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise FileFormatError(f"{path}: not a KITTI poses file ({e})") from None
    if rows.shape[1] != 12:
        raise FileFormatError(f"{path}: rows have {rows.shape[1]} values, a KITTI pose has 12 (a 3x4 matrix)")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def lzf_decompress(data: bytes, size: int) -> bytes:
    """LZF (liblzf, as PCL's binary_compressed uses) -> exactly `size` bytes; raises ValueError on corrupt input.

    Each control byte starts a literal run (ctrl < 32: copy ctrl + 1 bytes) or a back-reference (length
    ctrl >> 5, plus a byte when 7, plus 2; distance from the low 5 bits and the next byte, plus 1).
    """
    out = bytearray()
    i = 0
    try:
        while i < len(data):
            ctrl = data[i]
            i += 1
            if ctrl < 32:
                if i + ctrl + 1 > len(data):
                    raise ValueError("literal run past the end of the data")
                out += data[i : i + ctrl + 1]
                i += ctrl + 1
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            start = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            length += 2
            if start < 0:
                raise ValueError("back-reference before the start of the output")
            chunk = out[start : start + length]
            out += (chunk * (length // len(chunk) + 1))[:length]  # an overlapping reference repeats its pattern
    except IndexError:
        raise ValueError("data ends inside a back-reference") from None
    if len(out) != size:
        raise ValueError(f"decompressed to {len(out)} bytes, expected {size}")
    return bytes(out)


def _read_bytes(path: Path | str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise FileFormatError(f"cannot read {path}: {e.strerror or e}") from None


def _read_points_file(path: Path | str, point: np.dtype, what: str) -> bytes:
    raw = _read_bytes(path)
    if len(raw) % point.itemsize:
        raise FileFormatError(f"{path}: {len(raw)} bytes is not a whole number of {point.itemsize}-byte points; "
                              f"not a complete {what} file (truncated?)")
    return raw


def _pcd_header(raw: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    """Header lines up to and including DATA -> (key -> values, offset of the first data byte)."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise FileFormatError(f"{path}: no DATA line; not a PCD file, or its header is truncated")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key.upper() not in PCD_HEADER_KEYS:
            raise FileFormatError(f"{path}: unexpected PCD header line {line[:60]!r}")
        header[key.upper()] = values
    return header, pos


def _pcd_fields(header: dict[str, list[str]], path: Path) -> tuple[list[FieldSpec], int]:
    """FIELDS/SIZE/TYPE/COUNT -> field specs packed in order (PCD has no padding), and the point size."""
    names = header.get("FIELDS", [])
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not names or not (len(names) == len(sizes) == len(types) == len(counts)):
        raise FileFormatError(f"{path}: FIELDS, SIZE, TYPE and COUNT must list the same number of entries "
                              f"({len(names)}, {len(sizes)}, {len(types)}, {len(counts)})")
    specs, offset = [], 0
    for name, size, kind, count in zip(names, sizes, types, counts, strict=True):
        numpy_type = PCD_TYPES.get((kind.upper(), int(size) if size.isdigit() else -1))
        if numpy_type is None or not count.isdigit():
            raise FileFormatError(f"{path}: field {name!r} has TYPE {kind} SIZE {size} COUNT {count}, "
                                  f"not one PCD defines (F 4/8, U or I 1/2/4/8)")
        specs.append(FieldSpec(name, offset, np.dtype("<" + numpy_type), int(count)))
        offset += specs[-1].nbytes
    return specs, offset


def _pcd_point_count(header: dict[str, list[str]], path: Path) -> int:
    try:
        width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [str(width * height)])[0])
    except (KeyError, IndexError, ValueError):
        raise FileFormatError(f"{path}: WIDTH, HEIGHT or POINTS missing or not integers") from None
    if points != width * height:
        raise FileFormatError(f"{path}: POINTS {points} is not WIDTH x HEIGHT = {width} x {height}")
    return points


def _pcd_ascii_blocks(body: bytes, specs: list[FieldSpec], n: int, path: Path) -> Iterable[np.ndarray]:
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError:
        raise FileFormatError(f"{path}: ascii data holds something that is not a number") from None
    columns = sum(f.count for f in specs)
    if values.size != n * columns:
        raise FileFormatError(f"{path}: ascii data has {values.size} values, not {n} points x {columns} values (truncated?)")
    table = values.reshape(n, columns)
    starts = np.cumsum([0] + [f.count for f in specs])
    with np.errstate(invalid="ignore"):  # a nan in an integer column becomes an arbitrary integer, as in PCL
        return [table[:, start : start + f.count].astype(f.type) for f, start in zip(specs, starts, strict=False)]


def _pcd_compressed_blocks(body: bytes, specs: list[FieldSpec], n: int, itemsize: int, path: Path) -> Iterable[np.ndarray]:
    """binary_compressed: uint32 compressed size, uint32 size, LZF data holding each field's values for all points in turn."""
    if len(body) < 8:
        raise FileFormatError(f"{path}: binary_compressed data is missing its size words (truncated?)")
    compressed_size, size = struct.unpack_from("<II", body)
    if size != n * itemsize:
        raise FileFormatError(f"{path}: binary_compressed holds {size} bytes, not {n} points x {itemsize} bytes")
    if len(body) - 8 < compressed_size:
        raise FileFormatError(f"{path}: binary_compressed data has {len(body) - 8} of its {compressed_size} bytes (truncated?)")
    try:
        fields = lzf_decompress(body[8 : 8 + compressed_size], size)
    except ValueError as e:
        raise FileFormatError(f"{path}: corrupt binary_compressed data: {e}") from None
    starts = np.cumsum([0] + [n * f.nbytes for f in specs])
    return [np.frombuffer(fields, np.uint8, count=n * f.nbytes, offset=int(at)) for f, at in zip(specs, starts, strict=False)]


def _interleave(blocks: Iterable[np.ndarray], specs: list[FieldSpec], itemsize: int, n: int) -> np.ndarray:
    """Per-field blocks (each field's n values) -> n packed point records, as raw bytes (n x itemsize uint8)."""
    records = np.empty((n, itemsize), dtype=np.uint8)
    for f, block in zip(specs, blocks, strict=True):
        records[:, f.offset : f.offset + f.nbytes] = np.ascontiguousarray(block).view(np.uint8).reshape(n, f.nbytes)
    return records

