"""The street drive the speed benchmarks share (a helper module, not a benchmark).

One lap around a simulated city block (:func:`dsmnet_ros.sim.capture.simulate_loop`, VLP-16,
seed 0, 200 frames at 10 Hz, about 25k points per cloud), with KISS-ICP priors run here on the
same frames (so the KISS-ICP per-frame cost is measured on exactly the frames the refiner gets).
The lap ends where it started, so laps can be streamed one after another as a drive that keeps
revisiting: lap ``L`` frame ``i`` has the stamp ``(L * n + i) * 100 ms`` and the odometry pose
``D^L @ T_kiss[i]``, with ``D`` the lap's odometry end-to-start motion, so the odometry stays
continuous (and keeps its drift, as a real one would).

The lap is cached in ``/tmp/dsmnet_street_drive_<frames>.npz`` (simulating takes about a minute).
"""
from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PERIOD_NS = 100_000_000


@dataclass
class StreetDrive:
    clouds: list[np.ndarray]  # n arrays (N_i, 3) float32, sensor frame
    T_odom_sensor: np.ndarray  # (n, 4, 4) KISS-ICP poses of one lap
    T_world_sensor_gt: np.ndarray  # (n, 4, 4)
    kiss_s_per_frame: float  # KISS-ICP wall time per frame on these clouds (median of 3 runs)

    @property
    def n(self) -> int:
        return len(self.clouds)

    def lap_motion(self) -> np.ndarray:
        """D: the odometry pose of a lap's first frame, after the previous lap (4, 4)."""
        from dsmnet_ros.geometry.se3 import invert

        T = self.T_odom_sensor
        step = invert(T[-2]) @ T[-1]  # one more step at the lap's last velocity ...
        return T[-1] @ step @ invert(T[0])  # ... lands on the next lap's first frame

    def frame(self, k: int, D: np.ndarray | None = None) -> tuple[int, np.ndarray, np.ndarray]:
        """(stamp_ns, (N, 3) cloud, T_odom_sensor (4, 4)) of streamed frame ``k`` (laps repeat)."""
        lap, i = divmod(k, self.n)
        D = self.lap_motion() if D is None else D
        return (1_700_000_000_000_000_000 + k * PERIOD_NS, self.clouds[i],
                np.linalg.matrix_power(D, lap) @ self.T_odom_sensor[i])

    def score_trajectory(self, stamps_ns: np.ndarray, T_refined: np.ndarray, D: np.ndarray) -> dict[str, object]:
        """ATE (m, no alignment) of refined keyframe poses at streamed stamps ``stamps_ns`` and of
        the input odometry at the same stamps, against the truth, over all and lap by lap
        (``by_lap_input_refined_m``: [lap, input, refined] rows)."""
        from dsmnet_ros.eval.metrics import ate_rmse

        k = (np.asarray(stamps_ns, dtype=np.int64) - self.frame(0, D)[0]) // PERIOD_NS
        truth = self.T_world_sensor_gt[k % self.n]
        odom = np.stack([self.frame(int(i), D)[2] for i in k])
        laps = k // self.n
        by_lap = [[int(m), round(ate_rmse(odom[laps == m], truth[laps == m]), 3),
                   round(ate_rmse(T_refined[laps == m], truth[laps == m]), 3)] for m in np.unique(laps)]
        return {"keyframes": len(k), "ate_input_m": round(ate_rmse(odom, truth), 3),
                "ate_refined_m": round(ate_rmse(T_refined, truth), 3), "by_lap_input_refined_m": by_lap}


def load_drive(n_frames: int = 200, *, verbose: bool = True) -> StreetDrive:
    cache = Path(tempfile.gettempdir()) / f"dsmnet_street_drive_{n_frames}.npz"
    if cache.exists():
        data = np.load(cache)
        clouds = [data[f"cloud_{i}"] for i in range(int(data["n"]))]
        return StreetDrive(clouds, data["T_odom"], data["T_gt"], float(data["kiss_s"]))
    from dsmnet_ros.odometry.runner import run_odometry
    from dsmnet_ros.sim.capture import simulate_loop

    t0 = time.perf_counter()
    capture = simulate_loop(sensor="vlp16", seed=0, n_frames=n_frames, odometry="gt", gt_max_views=1)
    clouds = [c.astype(np.float32) for c in capture.frames_xyz()]
    if verbose:
        print(f"street_drive: simulated {len(clouds)} frames in {time.perf_counter() - t0:.0f} s "
              f"({np.median([len(c) for c in clouds]):.0f} points median)", flush=True)
    times, poses = [], None
    for _ in range(3):
        t0 = time.perf_counter()
        poses = run_odometry(clouds, capture.stamps_ns, "kiss", initial=capture.T_world_sensor_gt[0])
        times.append((time.perf_counter() - t0) / len(clouds))
    kiss_s = float(np.median(times))
    np.savez(cache, n=len(clouds), T_odom=poses, T_gt=capture.T_world_sensor_gt, kiss_s=kiss_s,
             **{f"cloud_{i}": c for i, c in enumerate(clouds)})
    return StreetDrive(clouds, poses, capture.T_world_sensor_gt, kiss_s)


if __name__ == "__main__":
    drive = load_drive()
    print(f"{drive.n} frames, KISS-ICP {drive.kiss_s_per_frame * 1e3:.1f} ms/frame")
