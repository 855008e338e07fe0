"""The refiner on adversarial odometry built from the training seeds' ground truth (a script, not
a test). None of these inputs is in the scenario suite (``dsmnet benchmark --suite``).

Each input is derived from the simulated scene's ground-truth trajectory:

- ``glitch``: a good stack (1 cm / 0.1 deg white noise), 0.5 m / 5 deg off for one frame in 50;
- ``jump``: the same stack, jumping by 0.5 m / 0.3 m / 3 deg halfway through and staying there;
- ``stall``: the same stack reporting no motion for 15 frames from a third of the way;
- ``scale09`` / ``scale11``: wheel odometry whose every step is 0.9x / 1.1x too long;
- ``yawdrift``: a heading that drifts by 0.1 deg per frame.

Glitches of other shapes (not in the default run; ``--inputs glitch2 glitchx glitchrot
glitchbig``), each on the good stack, one frame in 50 from frame 25:

- ``glitch2``: two consecutive frames 0.5 m / 5 deg off;
- ``glitchx``: 0.3 m along the sensor's own x axis only (a corridor's axis when walking);
- ``glitchrot``: 3 deg of yaw about the sensor, no translation;
- ``glitchbig``: 2 m / 20 deg off.

Every case runs through ``dsmnet_ros.eval.suite.run_case``, as the suite does, and is judged by
the suite's never-harm rule (refined ATE <= 1.02x input, raw-cloud F >= input F - 0.01). Training
seeds only: these are for finding failures, not for a table to tune on.

    . launch_scripts/env.sh && python benchmarks/bench_adversarial.py --out /tmp/bench_adversarial
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dsmnet_ros.threads import limit_blas_threads  # noqa: E402

INPUTS = ("glitch", "jump", "stall", "scale09", "scale11", "yawdrift")
GLITCHES = ("glitch2", "glitchx", "glitchrot", "glitchbig")


def derive(capture, kind: str, seed: int):
    """The capture with its odometry replaced by the adversarial input ``kind``."""
    from dsmnet_ros.geometry.se3 import exp_se3, invert
    from dsmnet_ros.odometry.drift import PoseNoiseModel, noisy_poses

    gt = capture.T_world_sensor_gt
    if kind in ("glitch", "jump", "stall") + GLITCHES:
        T = noisy_poses(gt, seed=seed + 77, model=PoseNoiseModel(0.01, 0.1))
        world_glitch = exp_se3(np.array([0.0, 0.0, np.radians(5.0), 0.5, -0.3, 0.1]))
        if kind == "glitch":
            for k in range(25, len(T), 50):
                T[k] = world_glitch @ T[k]
        elif kind in GLITCHES:
            for k in range(25, len(T), 50):
                if kind == "glitch2":
                    T[k:k + 2] = world_glitch @ T[k:k + 2]
                elif kind == "glitchx":
                    T[k] = T[k] @ exp_se3(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]))
                elif kind == "glitchrot":
                    T[k] = T[k] @ exp_se3(np.array([0.0, 0.0, np.radians(3.0), 0.0, 0.0, 0.0]))
                else:
                    T[k] = exp_se3(np.array([0.0, 0.0, np.radians(20.0), 2.0, -1.0, 0.2])) @ T[k]
        elif kind == "jump":
            h = len(T) // 2
            T[h:] = exp_se3(np.array([0.0, 0.0, np.radians(3.0), 0.5, 0.3, 0.0])) @ T[h:]
        else:
            h = len(T) // 3
            T[h:h + 15] = T[h]
            T[h + 15:] = T[h] @ (invert(gt[h + 14]) @ gt[h + 15:])
    elif kind in ("scale09", "scale11", "yawdrift"):
        T = gt.copy()
        factor = {"scale09": 0.9, "scale11": 1.1}.get(kind, 1.0)
        turn = exp_se3(np.array([0.0, 0.0, np.radians(0.1), 0.0, 0.0, 0.0])) if kind == "yawdrift" else np.eye(4)
        for k in range(1, len(T)):
            step = invert(gt[k - 1]) @ gt[k]
            step[:3, 3] *= factor
            T[k] = T[k - 1] @ step @ turn
    else:
        raise SystemExit(f"unknown input {kind!r}; choose from {', '.join(INPUTS + GLITCHES)}")
    return dataclasses.replace(capture, T_world_sensor_odom=T, name=capture.name.replace("/gt", "/" + kind))


def main() -> int:
    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="*", default=["street", "loop", "corridor", "object"])
    parser.add_argument("--inputs", nargs="*", default=list(INPUTS), choices=INPUTS + GLITCHES)
    parser.add_argument("--seeds", nargs="*", type=int, default=[1, 2, 3], help="training seeds (default 1 2 3)")
    parser.add_argument("--backend", default="gicp")
    parser.add_argument("--out", default="docs/bench_adversarial", help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.eval import suite

    if any(s not in suite.SPLIT_SEEDS["train"] for s in args.seeds):
        parser.error(f"--seeds must be training seeds {suite.SPLIT_SEEDS['train']}")
    t0 = time.perf_counter()
    rows = []
    for scene in args.scenes:
        for seed in args.seeds:
            capture, _ = suite.simulate_scene(scene, seed, "train", "gt")
            for kind in args.inputs:
                row = suite.run_case(derive(capture, kind, seed), scene, args.backend, seed=seed, odometry=kind)
                harmed = not (row.ate_out_m <= 1.02 * row.ate_in_m and row.f_raw_out >= row.f_raw_in - 0.01)
                rows.append((row, harmed))
                print(suite.format_row(row), "HARMED" if harmed else "", flush=True)
    minutes = (time.perf_counter() - t0) / 60.0
    command = "python benchmarks/bench_adversarial.py " + " ".join(sys.argv[1:])
    lines = ["# The refiner on adversarial odometry (training seeds)", "",
             f"Command: `{command.strip()}` (after `. launch_scripts/env.sh`); backend `{args.backend}`; "
             f"{minutes:.1f} min. Inputs: see the script's docstring. Harmed: refined ATE > 1.02x input, "
             "or the raw clouds' F under the refined poses more than 0.01 below the input's.", "",
             "| case | ATE in (m) | ATE out (m) | ratio | F raw in | F raw out | re-localised | harmed |",
             "|---|---|---|---|---|---|---|---|"]
    for row, harmed in rows:
        lines.append(f"| {row.case} | {row.ate_in_m:.4f} | {row.ate_out_m:.4f} | {row.ate_ratio:.2f} | "
                     f"{row.f_raw_in:.3f} | {row.f_raw_out:.3f} | {row.relocations} | {'**yes**' if harmed else 'no'} |")
    n_harmed = sum(h for _, h in rows)
    lines += ["", f"Harmed: {n_harmed} of {len(rows)}."]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_md, tmp_json = out.with_suffix(".md.tmp"), out.with_suffix(".json.tmp")
    tmp_md.write_text("\n".join(lines) + "\n")
    tmp_json.write_text(json.dumps({"command": command.strip(), "minutes": minutes,
                                    "rows": [dict(suite.rows_as_dicts([r])[0], harmed=h) for r, h in rows]}, indent=2))
    tmp_md.replace(out.with_suffix(".md"))
    tmp_json.replace(out.with_suffix(".json"))
    print(f"harmed {n_harmed} of {len(rows)}; wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
