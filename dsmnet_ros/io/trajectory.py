"""TUM trajectories (``t x y z qx qy qz qw``, t in seconds), read and written; evo reads them."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dsmnet_ros.errors import InputFileError, OutputFileError
from dsmnet_ros.geometry.se3 import T_from_xyz_quat, xyz_quat_from_T
from dsmnet_ros.io.atomic import atomic_write_text


def write_tum(path: str | os.PathLike[str], stamps_ns: np.ndarray, poses: np.ndarray) -> Path:
    """Write poses (N, 4, 4) ``T_world_body`` at integer-nanosecond stamps, atomically."""
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps_ns) != len(poses):
        raise OutputFileError(f"write_tum: {len(stamps_ns)} stamps for {len(poses)} poses")
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    bad = np.flatnonzero(~np.all(np.isfinite(poses.reshape(len(poses), 16)), axis=1))
    if len(bad):
        raise OutputFileError(f"write_tum {Path(path)}: pose {int(bad[0])} (stamp {int(stamps_ns[bad[0]])} ns) "
                              "has non-finite values")
    lines = []
    for stamp, T in zip(stamps_ns, poses):
        xyz, q = xyz_quat_from_T(np.asarray(T, dtype=np.float64))
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        lines.append(f"{sec}.{nsec:09d} " + " ".join(f"{v:.9f}" for v in (*xyz, *q)))
    return atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def read_tum(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (stamps_ns (N,), poses (N, 4, 4)). Comment lines (#) are skipped."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"TUM trajectory {p} does not exist")
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) != 8:
            raise InputFileError(f"{p}:{lineno}: expected 8 columns 't x y z qx qy qz qw', got {len(cols)}")
        try:
            values = [float(c) for c in cols[1:]]
        except ValueError as err:
            raise InputFileError(f"{p}:{lineno}: not a number ({err})") from err
        stamps.append(seconds_to_ns(cols[0]))
        poses.append(T_from_xyz_quat(np.array(values[:3]), np.array(values[3:])))
    return np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)


def seconds_to_ns(text: str) -> int:
    """Exact decimal seconds -> integer ns (no float rounding for 9-digit fractions)."""
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    frac = (frac + "000000000")[:9]
    return sign * (int(whole or 0) * 1_000_000_000 + int(frac))
