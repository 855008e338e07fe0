"""Binary little-endian PLY point clouds (xyz float32 plus optional float/uint8 scalar fields)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dsmnet_ros.errors import InputFileError, OutputFileError
from dsmnet_ros.io.atomic import atomic_write_bytes

_PLY_TYPES = {
    "f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short",
    "u4": "uint", "i4": "int",
}
_PLY_TO_NP = {v: k for k, v in _PLY_TYPES.items()} | {
    "float32": "f4", "float64": "f8", "uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2",
    "uint32": "u4", "int32": "i4",
}


def write_ply(path: str | os.PathLike[str], points: np.ndarray, **fields: np.ndarray) -> Path:
    """Write (N, 3) points and per-point scalar ``fields`` (each (N,)) as binary PLY, atomically."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise OutputFileError(f"write_ply: points must be (N, 3), got {points.shape}")
    columns = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    for name, values in fields.items():
        values = np.asarray(values)
        if values.shape != (len(points),):
            raise OutputFileError(f"write_ply: field {name!r} has shape {values.shape}, expected ({len(points)},)")
        columns.append((name, values))
    dtype = np.dtype([(n, "<" + v.dtype.str[1:]) for n, v in columns])
    for _, v in columns:
        if v.dtype.str[1:] not in _PLY_TYPES:
            raise OutputFileError(f"write_ply: unsupported field dtype {v.dtype}")
    rows = np.empty(len(points), dtype=dtype)
    for n, v in columns:
        rows[n] = v
    header = ["ply", "format binary_little_endian 1.0", "comment written by dsmnet_ros",
              f"element vertex {len(points)}"]
    header += [f"property {_PLY_TYPES[v.dtype.str[1:]]} {n}" for n, v in columns]
    header.append("end_header")
    return atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + rows.tobytes())


def read_ply(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY (binary LE/BE or ASCII) -> {'points': (N,3) f4, field: (N,)}.

    Raises :class:`InputFileError` for a missing, unreadable or malformed file."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"PLY file {p} does not exist")
    try:
        return _parse_ply(p, p.read_bytes())
    except InputFileError:
        raise
    except (ValueError, IndexError, UnicodeDecodeError) as err:  # numbers or counts that do not parse
        raise InputFileError(f"{p}: malformed PLY ({type(err).__name__}: {err})") from err


def _parse_ply(p: Path, data: bytes) -> dict[str, np.ndarray]:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputFileError(f"{p} is not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.index(b"\n", end) + 1
    header = data[:body_start].decode("ascii", errors="replace").splitlines()
    fmt = None
    count = 0
    props: list[tuple[str, str]] = []
    in_vertex = False
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                count = int(tok[2])
            elif props:
                break  # only the vertex element is read; it must come first to be parsed
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise InputFileError(f"{p}: list properties in the vertex element are not supported")
            if tok[1] not in _PLY_TO_NP:
                raise InputFileError(f"{p}: unknown PLY property type {tok[1]!r}")
            props.append((tok[2], _PLY_TO_NP[tok[1]]))
    names = [n for n, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise InputFileError(f"{p}: vertex element lacks x/y/z (has {names})")
    if fmt == "ascii":
        text = data[body_start:].decode("ascii").split()
        values = np.array(text[: count * len(props)], dtype=np.float64).reshape(count, len(props))
        table = {n: values[:, i].astype(t) for i, (n, t) in enumerate(props)}
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in props])
        need = dtype.itemsize * count
        if len(data) - body_start < need:
            raise InputFileError(f"{p}: truncated ({len(data) - body_start} bytes of vertex data, need {need})")
        rows = np.frombuffer(data, dtype=dtype, count=count, offset=body_start)
        table = {n: rows[n].astype(rows[n].dtype.newbyteorder("=")) for n in names}
    else:
        raise InputFileError(f"{p}: unknown PLY format {fmt!r}")
    out = {"points": np.stack([table["x"], table["y"], table["z"]], axis=1).astype(np.float32)}
    out.update({n: v for n, v in table.items() if n not in ("x", "y", "z")})
    return out
