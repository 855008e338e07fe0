"""Benchmark msgs_adapters' PointCloud2 decode/encode against a plain ``struct`` loop (not a test).

Clouds: VLP-16 sized (30 000 points) and HDL-64 sized (130 000 points), in the simulator's
XYZIRT layout (``msgs_adapters.XYZIRT_DTYPE``, point_step 24) and in velodyne_pointcloud's packed
ROS 2 layout (point_step 22, so every other point is unaligned). 1% of the points are NaN
no-returns, which both decoders drop.

Measured, as medians of several runs (the first run of each is discarded as warm-up):

* decode: ``read_xyz(cloud)`` -> (N, 3) float32, finite points only;
* times: ``read_point_times(cloud)`` -> (N,) float64 seconds;
* encode: ``create_cloud_structured(points, ...)`` -> PointCloud2 (rclpy and rosbags classes),
  and ``create_cloud_xyz32(header, xyz)``;
* reference: one ``struct.unpack_from`` / ``struct.pack_into`` per point.

Usage::

    . launch_scripts/env.sh
    python benchmarks/bench_msgs_adapters.py [--repeats 50] [--reference-repeats 5] [--out docs/bench_msgs_adapters.md]

It prints a table, writes it (with the command, machine and versions) to ``--out`` and rewrites
the figures section of ``--summary`` (docs/MSGS_ADAPTERS.md, between the markers below).
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import msgs_adapters as ma  # noqa: E402
from dsmnet_ros.io.atomic import atomic_write_text  # noqa: E402

SIZES = {"VLP-16 (30k)": 30_000, "HDL-64 (130k)": 130_000}
LAYOUTS = {"XYZIRT_DTYPE (step 24)": ma.XYZIRT_DTYPE, "velodyne packed (step 22)": ma.VELODYNE_PACKED_DTYPE}
STAMP_NS = 1_700_000_000_000_000_000
#: Issue #3 targets: decode at least this many times faster than struct, and at most this long for 130k.
TARGET_RATIO = 100.0
TARGET_DECODE_MS_130K = 2.0
SUMMARY_BEGIN = "<!-- bench_msgs_adapters:begin (written by benchmarks/bench_msgs_adapters.py) -->"
SUMMARY_END = "<!-- bench_msgs_adapters:end -->"


@dataclass
class Row:
    size: str
    layout: str
    operation: str
    flavour: str
    median_ms: float
    reference_ms: float | None

    @property
    def ratio(self) -> float | None:
        return None if self.reference_ms is None else self.reference_ms / self.median_ms


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` in milliseconds over ``repeats`` runs, after one warm-up run."""
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - start) / 1e6)
    return statistics.median(samples)


def make_points(n: int, dtype: np.dtype, seed: int = 0) -> np.ndarray:
    """A Velodyne-like sweep: 16 rings, azimuth order, 0.1 s scan, 1% NaN no-returns."""
    rng = np.random.default_rng(seed)
    points = np.zeros(n, dtype=dtype)
    azimuth = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.arange(n) % 16
    elevation = np.deg2rad(-15.0 + 2.0 * ring)
    distance = rng.uniform(1.0, 60.0, n)
    points["x"] = distance * np.cos(elevation) * np.cos(azimuth)
    points["y"] = distance * np.cos(elevation) * np.sin(azimuth)
    points["z"] = distance * np.sin(elevation)
    points["intensity"] = rng.uniform(0.0, 255.0, n)
    points["ring"] = ring
    points["time"] = np.linspace(0.0, 0.1, n, endpoint=False)
    no_return = rng.choice(n, size=n // 100, replace=False)
    for axis in "xyz":
        points[axis][no_return] = np.nan
    return points


def struct_decode_xyz(cloud: object) -> np.ndarray:
    """Reference: one struct.unpack_from per point, NaN check in Python, then to float32."""
    data = bytes(cloud.data)
    step = cloud.point_step
    unpack = struct.Struct("<fff").unpack_from
    out = []
    for index in range(cloud.width * cloud.height):
        x, y, z = unpack(data, index * step)
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            out.append((x, y, z))
    return np.array(out, dtype=np.float32)


def struct_encode(points: np.ndarray) -> bytes:
    """Reference: one struct.pack_into per point of all six XYZIRT fields (at their offsets)."""
    dtype = points.dtype
    offsets = [dtype.fields[name][1] for name in dtype.names]
    # x, y, z, intensity are contiguous float32; ring uint16; time float32 at its own offset.
    head = struct.Struct("<ffffH")
    tail = struct.Struct("<f")
    buffer = bytearray(len(points) * dtype.itemsize)
    for index, (x, y, z, intensity, ring, t) in enumerate(points.tolist()):
        base = index * dtype.itemsize
        head.pack_into(buffer, base, x, y, z, intensity, ring)
        tail.pack_into(buffer, base + offsets[5], t)
    return bytes(buffer)


def cloud_classes() -> dict[str, type]:
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import PointCloud2

    typestore = get_typestore(Stores.ROS2_JAZZY)
    return {"rclpy": PointCloud2, "rosbags": typestore.types["sensor_msgs/msg/PointCloud2"]}


def run(repeats: int, reference_repeats: int) -> list[Row]:
    rows: list[Row] = []
    classes = cloud_classes()
    for size_name, n in SIZES.items():
        for layout_name, dtype in LAYOUTS.items():
            points = make_points(n, dtype)
            clouds = {flavour: ma.create_cloud_structured(points, frame_id="velodyne", stamp_ns=STAMP_NS,
                                                          msg_cls=cls) for flavour, cls in classes.items()}
            reference_cloud = clouds["rosbags"]
            expected = ma.read_xyz(reference_cloud)
            if not np.array_equal(struct_decode_xyz(reference_cloud), expected):
                raise SystemExit("struct reference and read_xyz disagree; refusing to report timings")
            if struct_encode(points) != ma.read_points(reference_cloud).tobytes():
                raise SystemExit("struct reference encoder and create_cloud_structured disagree")
            ref_decode = median_ms(lambda: struct_decode_xyz(reference_cloud), reference_repeats)
            ref_encode = median_ms(lambda: struct_encode(points), reference_repeats)
            for flavour, cloud in clouds.items():
                cls = classes[flavour]
                rows.append(Row(size_name, layout_name, "decode read_xyz -> (N,3) f32", flavour,
                                median_ms(lambda c=cloud: ma.read_xyz(c), repeats), ref_decode))
                rows.append(Row(size_name, layout_name, "read_point_times -> (N,) f64", flavour,
                                median_ms(lambda c=cloud: ma.read_point_times(c), repeats), None))
                rows.append(Row(size_name, layout_name, "encode create_cloud_structured", flavour,
                                median_ms(lambda k=cls: ma.create_cloud_structured(
                                    points, frame_id="velodyne", stamp_ns=STAMP_NS, msg_cls=k), repeats),
                                ref_encode))
                rows.append(Row(size_name, layout_name, "encode create_cloud_xyz32 (N,3)", flavour,
                                median_ms(lambda c=cloud: ma.create_cloud_xyz32(c.header, expected), repeats), None))
            rows.append(Row(size_name, layout_name, "reference struct decode", "-", ref_decode, None))
            rows.append(Row(size_name, layout_name, "reference struct encode", "-", ref_encode, None))
    return rows


def table(rows: list[Row]) -> str:
    lines = ["| cloud | layout | operation | flavour | median ms | struct ms | speed-up |",
             "|---|---|---|---|---:|---:|---:|"]
    for row in rows:
        reference = "" if row.reference_ms is None else f"{row.reference_ms:.1f}"
        ratio = "" if row.ratio is None else f"{row.ratio:.0f}x"
        lines.append(f"| {row.size} | {row.layout} | {row.operation} | {row.flavour} | {row.median_ms:.3f} | "
                     f"{reference} | {ratio} |")
    return "\n".join(lines)


def verdict(rows: list[Row]) -> list[str]:
    decodes = [r for r in rows if r.operation.startswith("decode")]
    worst_ratio = min(r.ratio for r in decodes)
    worst_130k = max(r.median_ms for r in decodes if r.size.startswith("HDL-64"))
    return [
        f"- slowest decode speed-up over struct: {worst_ratio:.0f}x (target >= {TARGET_RATIO:.0f}x): "
        f"{'met' if worst_ratio >= TARGET_RATIO else 'NOT met'}",
        f"- slowest 130k-point decode: {worst_130k:.3f} ms (target <= {TARGET_DECODE_MS_130K} ms): "
        f"{'met' if worst_130k <= TARGET_DECODE_MS_130K else 'NOT met'}",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50, help="runs per msgs_adapters measurement")
    parser.add_argument("--reference-repeats", type=int, default=5, help="runs per struct reference measurement")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "bench_msgs_adapters.md")
    parser.add_argument("--summary", type=Path, default=REPO / "docs" / "MSGS_ADAPTERS.md",
                        help="doc whose figures section (between markers) is rewritten, if it exists")
    args = parser.parse_args(argv)
    rows = run(args.repeats, args.reference_repeats)
    import numpy

    command = "python benchmarks/bench_msgs_adapters.py" + "".join(f" {a}" for a in (argv or sys.argv[1:]))
    body = "\n".join([
        "# msgs_adapters benchmark",
        "",
        "Written by `benchmarks/bench_msgs_adapters.py` (do not edit by hand). Medians of "
        f"{args.repeats} runs (struct reference: {args.reference_repeats}), after one warm-up run.",
        "",
        f"- command: `. launch_scripts/env.sh && {command}`",
        f"- date (UTC): {datetime.now(UTC).strftime('%Y-%m-%d %H:%M')}",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}; "
        f"Python {platform.python_version()}, numpy {numpy.__version__}; shared with other jobs, so "
        "expect some spread between runs",
        "- clouds: Velodyne-like sweeps, 1% NaN no-returns (dropped by both decoders); speed-up = "
        "struct ms / median ms",
        "",
        *verdict(rows),
        "",
        table(rows),
        "",
    ])
    print(body)
    atomic_write_text(args.out, body)
    print(f"wrote {args.out}")
    if args.summary is not None and args.summary.exists():
        update_summary(args.summary, rows, command, args)
        print(f"updated the figures section of {args.summary}")
    return 0


def update_summary(doc: Path, rows: list[Row], command: str, args: argparse.Namespace) -> None:
    """Rewrite the block between SUMMARY_BEGIN and SUMMARY_END in ``doc`` (docs/MSGS_ADAPTERS.md)."""
    text = doc.read_text(encoding="utf-8")
    if SUMMARY_BEGIN not in text or SUMMARY_END not in text:
        raise SystemExit(f"{doc} lacks the {SUMMARY_BEGIN} ... {SUMMARY_END} markers")
    picked = [r for r in rows if r.flavour in ("rclpy", "-") and r.layout.startswith("XYZIRT")
              and not r.operation.startswith("encode create_cloud_xyz32")]
    link = os.path.relpath(args.out, doc.parent)
    block = "\n".join([
        SUMMARY_BEGIN,
        f"Command: `. launch_scripts/env.sh && {command}` "
        f"({datetime.now(UTC).strftime('%Y-%m-%d %H:%M')} UTC, {os.cpu_count()}-CPU shared machine; "
        f"full table for both layouts and both message flavours: [{link}]({link})).",
        "",
        *verdict(rows),
        "",
        table(picked),
        SUMMARY_END,
    ])
    start = text.index(SUMMARY_BEGIN)
    end = text.index(SUMMARY_END) + len(SUMMARY_END)
    atomic_write_text(doc, text[:start] + block + text[end:])


if __name__ == "__main__":
    raise SystemExit(main())
