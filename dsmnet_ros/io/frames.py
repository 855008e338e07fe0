"""Readers for point-cloud frames and pose files recorded outside ROS.

* frames: PCD (ascii, binary, binary_compressed), PLY (via :mod:`dsmnet_ros.io.ply`), NPY
  ((N, 3+) array or structured with x, y, z), KITTI ``velodyne/*.bin`` (float32 x, y, z, r);
* pose files: TUM (``t x y z qx qy qz qw``) and KITTI (12 numbers per line, the top 3x4 of
  ``T_world_frame``), told apart by their column count;
* KITTI sequence metadata: ``times.txt`` and ``calib.txt``.

Every reader returns float32 ``points`` (N, 3) in the frame they were recorded in plus optional
per-point fields, and raises :class:`~dsmnet_ros.errors.InputFileError` naming the file and the
problem. Poses are float64 (4, 4) ``T_world_frame``; stamps are integer nanoseconds.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dsmnet_ros.errors import InputFileError

FRAME_SUFFIXES = (".pcd", ".ply", ".npy", ".bin")


class Frame(NamedTuple):
    """One frame: ``points`` (N, 3) float32 and ``fields`` {name: (N,) array} (e.g. intensity)."""

    points: np.ndarray
    fields: dict[str, np.ndarray]


def read_frame(path: str | os.PathLike[str]) -> Frame:
    """Read a frame, picking the reader by suffix (.pcd, .ply, .npy, .bin = KITTI velodyne)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if not p.is_file():
        raise InputFileError(f"frame {p} does not exist")
    if suffix == ".pcd":
        return read_pcd(p)
    if suffix == ".ply":
        from dsmnet_ros.io.ply import read_ply

        table = read_ply(p)
        points = table.pop("points")
        return Frame(points, _intensity_alias(table))
    if suffix == ".npy":
        return read_npy(p)
    if suffix == ".bin":
        return read_kitti_bin(p)
    raise InputFileError(f"frame {p}: unknown suffix {suffix!r} (expected one of {', '.join(FRAME_SUFFIXES)})")


def _intensity_alias(fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Map common reflectance names onto 'intensity' (PCL and KITTI spellings)."""
    out = dict(fields)
    for name in ("reflectance", "reflectivity", "remission", "scalar_intensity"):
        if "intensity" not in out and name in out:
            out["intensity"] = out.pop(name)
    return out


def read_kitti_bin(path: str | os.PathLike[str]) -> Frame:
    """KITTI velodyne scan: float32 records (x, y, z, reflectance) -> points + 'intensity'."""
    p = Path(path)
    data = p.read_bytes()
    if len(data) % 16:
        raise InputFileError(f"KITTI scan {p}: size {len(data)} bytes is not a multiple of 16 (x, y, z, r float32)")
    rows = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return Frame(np.ascontiguousarray(rows[:, :3]), {"intensity": rows[:, 3].copy()})


def read_npy(path: str | os.PathLike[str]) -> Frame:
    """NPY frame: (N, >=3) numbers (column 3, if any, is intensity) or a structured array with x, y, z."""
    p = Path(path)
    try:
        array = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputFileError(f"NPY frame {p} cannot be read: {err}") from err
    if array.dtype.names:
        names = set(array.dtype.names)
        if not {"x", "y", "z"} <= names:
            raise InputFileError(f"NPY frame {p}: structured array lacks x/y/z (has {sorted(names)})")
        points = np.stack([array["x"], array["y"], array["z"]], axis=-1).reshape(-1, 3).astype(np.float32)
        fields = {n: np.asarray(array[n]).reshape(-1) for n in array.dtype.names
                  if n not in ("x", "y", "z") and array.dtype[n].shape == ()}
        return Frame(points, _intensity_alias(fields))
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "fiu":
        raise InputFileError(f"NPY frame {p}: expected an (N, 3+) numeric array, got {array.dtype} {array.shape}")
    fields = {"intensity": array[:, 3].astype(np.float32)} if array.shape[1] > 3 else {}
    return Frame(np.ascontiguousarray(array[:, :3], dtype=np.float32), fields)


# ----------------------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def read_pcd(path: str | os.PathLike[str]) -> Frame:
    """PCL's PCD v0.7 (and 0.6 without VIEWPOINT): ascii, binary or binary_compressed (LZF).

    Points with a non-finite coordinate (PCL's NaN padding of organized clouds) are removed.
    """
    p = Path(path)
    data = p.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise InputFileError(f"PCD {p}: header has no DATA line")
        line = data[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        kinds = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n_points = int(header.get("POINTS", [str(width * height)])[0])
        encoding = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise InputFileError(f"PCD {p}: malformed header ({err!r})") from err
    if not (len(names) == len(sizes) == len(kinds) == len(counts)):
        raise InputFileError(f"PCD {p}: FIELDS/SIZE/TYPE/COUNT lengths differ")
    columns = []
    for name, size, kind, count in zip(names, sizes, kinds, counts):
        code = _PCD_TYPES.get((kind.upper(), size))
        if code is None:
            raise InputFileError(f"PCD {p}: field {name!r} has unsupported TYPE {kind} SIZE {size}")
        columns.append((name, "<" + code, count))
    if not {"x", "y", "z"} <= set(names):
        raise InputFileError(f"PCD {p}: FIELDS lack x/y/z (has {names})")
    dtype = np.dtype([(f"{n}__{i}" if names.count(n) > 1 else n, c, (k,) if k > 1 else ())
                      for i, (n, c, k) in enumerate(columns)])
    body = data[offset:]
    if encoding == "ascii":
        values = np.array(body.decode("ascii", errors="replace").split(), dtype=np.float64)
        per_point = sum(counts)
        if values.size < n_points * per_point:
            raise InputFileError(f"PCD {p}: truncated ascii data ({values.size} values, need {n_points * per_point})")
        values = values[: n_points * per_point].reshape(n_points, per_point)
        table = {}
        col = 0
        for (name, code, count) in columns:
            table[name] = values[:, col].astype(code) if count == 1 else values[:, col:col + count].astype(code)
            col += count
    elif encoding == "binary":
        need = dtype.itemsize * n_points
        if len(body) < need:
            raise InputFileError(f"PCD {p}: truncated binary data ({len(body)} bytes, need {need})")
        rows = np.frombuffer(body, dtype=dtype, count=n_points)
        table = {name: rows[dtype.names[i]] for i, (name, _, _) in enumerate(columns)}
    elif encoding == "binary_compressed":
        if len(body) < 8:
            raise InputFileError(f"PCD {p}: truncated binary_compressed header")
        compressed_size, raw_size = np.frombuffer(body[:8], dtype="<u4")
        if len(body) < 8 + int(compressed_size):
            raise InputFileError(f"PCD {p}: truncated compressed data")
        raw = lzf_decompress(body[8:8 + int(compressed_size)], int(raw_size))
        # column-major: all values of field 1, then of field 2, ...
        table = {}
        start = 0
        for name, code, count in columns:
            nbytes = np.dtype(code).itemsize * count * n_points
            chunk = np.frombuffer(raw, dtype=code, count=count * n_points, offset=start)
            table[name] = chunk if count == 1 else chunk.reshape(n_points, count)
            start += nbytes
        if start > len(raw):
            raise InputFileError(f"PCD {p}: decompressed data shorter than the header says")
    else:
        raise InputFileError(f"PCD {p}: unknown DATA encoding {encoding!r}")
    points = np.stack([table["x"], table["y"], table["z"]], axis=1).astype(np.float32)
    finite = np.all(np.isfinite(points), axis=1)
    fields = {n: np.asarray(v)[finite] for n, v in table.items()
              if n not in ("x", "y", "z", "_") and np.asarray(v).ndim == 1}
    return Frame(np.ascontiguousarray(points[finite]), _intensity_alias(fields))


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress LZF (liblzf's format, used by PCD binary_compressed) into ``expected_size`` bytes."""
    out = bytearray(expected_size)
    src, dst, n = 0, 0, len(data)
    try:
        while src < n:
            ctrl = data[src]
            src += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                length = ctrl + 1
                if src + length > n or dst + length > expected_size:
                    raise IndexError("literal run past the end")
                out[dst:dst + length] = data[src:src + length]
                src += length
                dst += length
            else:  # back reference
                length = ctrl >> 5
                if length == 7:
                    length += data[src]
                    src += 1
                ref = dst - ((ctrl & 0x1F) << 8) - data[src] - 1
                src += 1
                length += 2
                if ref < 0 or dst + length > expected_size:
                    raise IndexError("back reference out of range")
                for _ in range(length):  # may overlap itself: copy byte by byte
                    out[dst] = out[ref]
                    dst += 1
                    ref += 1
    except IndexError as err:
        raise InputFileError(f"corrupt LZF data in a binary_compressed PCD ({err})") from err
    if dst != expected_size:
        raise InputFileError(f"corrupt LZF data: {dst} bytes decompressed, header says {expected_size}")
    return bytes(out)


# ----------------------------------------------------------------------------------------------
# poses, times, calibration
# ----------------------------------------------------------------------------------------------

def read_kitti_poses(path: str | os.PathLike[str]) -> np.ndarray:
    """KITTI pose file: one line of 12 numbers (row-major 3x4) per frame -> (K, 4, 4) float64."""
    p = Path(path)
    rows = _numeric_rows(p, expected_columns=(12,))
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


def read_poses(path: str | os.PathLike[str]) -> tuple[np.ndarray | None, np.ndarray]:
    """A TUM or KITTI pose file -> (stamps_ns (K,) or None for KITTI, poses (K, 4, 4) float64)."""
    p = Path(path)
    rows = _numeric_rows(p, expected_columns=(8, 12))
    if not rows:
        raise InputFileError(f"pose file {p} holds no poses")
    if len(rows[0]) == 8:
        from dsmnet_ros.io.trajectory import read_tum

        return read_tum(p)
    return None, read_kitti_poses(p)


def read_times(path: str | os.PathLike[str]) -> np.ndarray:
    """KITTI ``times.txt`` (one time in seconds per line) -> (K,) int64 ns, exact for 9 decimals."""
    from dsmnet_ros.io.trajectory import seconds_to_ns

    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"times file {p} does not exist")
    stamps = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        try:
            float(text)
        except ValueError as err:
            raise InputFileError(f"{p}:{lineno}: not a time in seconds: {text!r}") from err
        stamps.append(seconds_to_ns(text))
    return np.array(stamps, dtype=np.int64)


def read_kitti_calib(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """KITTI odometry ``calib.txt`` -> {'P0'..'P3': (3, 4), 'Tr': (4, 4) T_cam0_velo} (float64)."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"calibration file {p} does not exist")
    calib: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputFileError(f"{p}:{lineno}: expected 'KEY: 12 numbers', got {line.strip()[:40]!r}")
        try:
            values = np.array(rest.split(), dtype=np.float64)
        except ValueError as err:
            raise InputFileError(f"{p}:{lineno}: {key.strip()} is not numeric") from err
        if values.size != 12:
            raise InputFileError(f"{p}:{lineno}: {key.strip()} has {values.size} numbers, expected 12")
        calib[key.strip()] = values.reshape(3, 4)
    if "Tr" not in calib:
        raise InputFileError(f"{p}: no 'Tr' (velodyne -> camera 0) entry")
    T = np.eye(4)
    T[:3, :] = calib["Tr"]
    calib["Tr"] = T
    return calib


def _numeric_rows(p: Path, expected_columns: tuple[int, ...]) -> list[list[float]]:
    if not p.is_file():
        raise InputFileError(f"pose file {p} does not exist")
    rows: list[list[float]] = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        cols = re.split(r"[\s,]+", text)
        if len(cols) not in expected_columns:
            raise InputFileError(f"{p}:{lineno}: {len(cols)} columns; expected "
                                 f"{' or '.join(map(str, expected_columns))} (TUM: 8, KITTI: 12)")
        if rows and len(cols) != len(rows[0]):
            raise InputFileError(f"{p}:{lineno}: {len(cols)} columns after lines of {len(rows[0])}")
        try:
            rows.append([float(c) for c in cols])
        except ValueError as err:
            raise InputFileError(f"{p}:{lineno}: not a number ({err})") from err
    return rows
