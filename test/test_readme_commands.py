"""Every README shell example that uses ``dsmnet`` or ``refiner`` runs as written (issue 16).

The README's fenced ``bash``/``sh``/``shell`` blocks whose commands call ``dsmnet`` or ``refiner``
are extracted in order and run, each as one ``bash -e`` script, in one temporary folder that
plays the checkout's root, so later blocks see the files earlier ones wrote. The rules, the only
ways in which a run differs from pasting a block into a terminal at the checkout's root:

1. **Skips.** A block right after a ``<!-- readme-test: skip (reason) -->`` line is not run (the
   reason says what it needs that this machine lacks, e.g. a ROS 2 workspace and ``ros2``).
2. **The checkout.** ``launch_scripts/`` at the start of a path means the checkout's folder
   (the README runs from the checkout's root; the test runs in a temporary folder).
3. **Sizes.** To keep CI fast, data sizes shrink: ``--frames N`` becomes ``--frames 4``,
   ``dsmnet simulate hpmb`` gets ``--groups 2``, a bare ``dsmnet benchmark`` runs as
   ``--quick --methods none --n-groups 2 --vehicle-frames 4`` (still the real command), and
   ``dsmnet replay`` plays ``--fast``.
4. **Long-running commands.** ``refiner`` in the foreground runs until :data:`FOREGROUND_S`
   seconds, is stopped with SIGINT and passes when it was still running then or exited 0; a
   command started with ``&`` is stopped with SIGINT when its block ends.
5. **Data the README names but does not make** (the KITTI sequence ``dataset/sequences/07``, the
   frames folder ``capture_dir/`` with ``poses.tum``) is made first by the simulator, in the
   layouts ``convert-kitti`` and ``convert-frames`` read.

A block fails the test when its script exits non-zero: the output names the block and command.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
from ros_helpers import ros_env

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
#: seconds a foreground ``refiner`` runs before it is stopped
FOREGROUND_S = 6
_FENCE = re.compile(r"^```(\w*)\s*$")
_SKIP = re.compile(r"<!--\s*readme-test:\s*skip\b(.*?)-->")
_COMMAND = re.compile(r"^\s*(dsmnet|refiner)(\s|$)")


def readme_blocks(text: str) -> list[dict]:
    """Fenced shell blocks in order: {'line', 'code', 'skip' (reason or None), 'runs' (bool)}."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        fence = _FENCE.match(lines[i])
        if fence and fence.group(1) in ("bash", "sh", "shell"):
            start, code = i, []
            i += 1
            while i < len(lines) and not lines[i].startswith("```"):
                code.append(lines[i])
                i += 1
            previous = next((ln for ln in reversed(lines[:start]) if ln.strip()), "")
            skip = _SKIP.search(previous)
            runs = any(_COMMAND.match(ln) for ln in code)
            blocks.append({"line": start + 1, "code": "\n".join(code),
                           "skip": skip.group(1).strip(" ()") if skip else None, "runs": runs})
        i += 1
    return blocks


def rewrite(code: str) -> str:
    """The block as the test runs it (rules 2 to 4 of the module docstring)."""
    out = ["set -eo pipefail", "trap 'for p in $(jobs -p); do kill -INT $p 2>/dev/null; done; wait' EXIT"]
    for line in code.splitlines():
        line = re.sub(r"(^|\s)launch_scripts/", rf"\g<1>{REPO}/launch_scripts/", line)
        line = re.sub(r"--frames\s+\d+", "--frames 4", line)
        if re.match(r"^\s*dsmnet simulate hpmb\b", line) and "--groups" not in line:
            line = line.replace("dsmnet simulate hpmb", "dsmnet simulate hpmb --groups 2", 1)
        if re.match(r"^\s*dsmnet benchmark\s*(#.*)?$", line):
            line = line.replace("dsmnet benchmark", "dsmnet benchmark --quick --methods none --n-groups 2 "
                                "--vehicle-frames 4", 1)
        if re.match(r"^\s*dsmnet replay\b", line) and "--fast" not in line:
            line = line.replace("dsmnet replay", "dsmnet replay --fast", 1)
        command = line.split("#", 1)[0].rstrip()
        if _COMMAND.match(line) and line.lstrip().startswith("refiner") and not command.endswith("&"):
            line = f"timeout -s INT {FOREGROUND_S} {command} || [ $? -eq 124 ]"
        out.append(line)
    return "\n".join(out) + "\n"


def make_named_data(root: Path) -> None:
    """Rule 5: the KITTI sequence and the frames folder the README converts, from the simulator."""
    from dsmnet_ros.io.trajectory import write_tum
    from dsmnet_ros.sim.capture import simulate_vehicle

    drive = simulate_vehicle(sensor="vlp16", seed=0, odometry="gt", n_frames=4)
    frames = [np.asarray(p, dtype=np.float32) for p in drive.frames_xyz()]
    gt = np.asarray(drive.T_world_sensor_gt, dtype=np.float64)
    seq = root / "dataset" / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "poses").mkdir()
    for k, points in enumerate(frames):
        np.column_stack([points, np.zeros(len(points), np.float32)]).astype("<f4").tofile(
            seq / "velodyne" / f"{k:06d}.bin")
    times_s = (np.asarray(drive.stamps_ns) - drive.stamps_ns[0]) / 1e9
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times_s))
    identity = "1 0 0 0 0 1 0 0 0 0 1 0"  # camera 0 = velodyne: KITTI poses are then the LiDAR's
    (seq / "calib.txt").write_text("".join(f"{p}: {identity}\n" for p in ("P0", "P1", "P2", "P3", "Tr")))
    gt_rel = np.linalg.inv(gt[0])[None] @ gt
    (seq / "poses" / "07.txt").write_text("".join(" ".join(f"{v:.9e}" for v in T[:3].reshape(-1)) + "\n"
                                                  for T in gt_rel))
    frames_dir = root / "capture_dir"
    frames_dir.mkdir()
    for k, points in enumerate(frames):
        np.save(frames_dir / f"frame_{k:03d}.npy", points)
    write_tum(root / "poses.tum", np.asarray(drive.stamps_ns, dtype=np.int64), gt)


def test_readme_blocks_are_found_and_the_rules_apply():
    blocks = readme_blocks(README.read_text())
    run = [b for b in blocks if b["runs"] and not b["skip"]]
    assert len(run) >= 2, "the README's dsmnet/refiner examples were not found"
    assert all(b["skip"] for b in blocks if b["runs"] and "ros2 run" in b["code"]), \
        "a block that needs ros2 must be marked skip with its reason"
    script = rewrite("refiner --ros-args -r points:=/p\ndsmnet simulate hpmb --out c.mcap\n"
                     "dsmnet simulate vehicle --frames 100 --out d.mcap\nrefiner --ros-args &\n")
    assert f"timeout -s INT {FOREGROUND_S} refiner --ros-args -r points:=/p || [ $? -eq 124 ]" in script
    assert "dsmnet simulate hpmb --groups 2 --out c.mcap" in script and "--frames 4 " in script
    assert "\nrefiner --ros-args &\n" in script


def test_every_readme_command_runs(tmp_path):
    make_named_data(tmp_path)
    env = ros_env()
    for block in readme_blocks(README.read_text()):
        if not block["runs"] or block["skip"]:
            continue
        script = rewrite(block["code"])
        done = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, (f"README.md block at line {block['line']} failed (exit "
                                      f"{done.returncode}):\n{block['code']}\n--- stdout\n{done.stdout[-3000:]}"
                                      f"\n--- stderr\n{done.stderr[-3000:]}")
    # what the examples promise exists: the capture, its refinement and the converted bags
    for name in ("capture.mcap", "drive.mcap", "refined.mcap", "refined_map.ply", "kitti07.mcap"):
        assert (tmp_path / name).exists(), name

