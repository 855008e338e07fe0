"""Loop closure: find a revisit, register it against the old keyframes, verify, hand it over.

A keyframe ``q`` is a candidate against an older keyframe ``c`` when, under the current graph
estimates, ``c`` lies within ``graph.loop_radius_m`` of ``q``, at least
``graph.loop_min_gap_keyframes`` keyframes and ``graph.loop_min_path_m`` metres of path earlier
(LIO-SAM's distance + time-gap rule). ``q``'s cloud is registered (small_gicp GICP) against the
union of ``graph.loop_submap_keyframes`` stored keyframes centred on ``c``. A prior that may be far
off (a revisit at least ``graph.loop_coarse_min_path_m`` of path later) gets a coarse stage: the
registration is started from several yaw offsets around the estimate and the best-fitting
result is kept; a local loop is registered once, from the prior. The result is verified (the
fraction of ``q``'s points within ``graph.loop_inlier_distance_m`` of the submap, and a GICP that
converged) and tested against the input's own relative pose (which it measures instead when that
fits as well) before it becomes a robust factor ``between(x_c, x_q)``; the graph removes it again
if the optimised poses disagree with it (:class:`~dsmnet_ros.pipeline.graph.PoseGraph`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsmnet_ros.config import GraphConfig
from dsmnet_ros.geometry import gicp_prep
from dsmnet_ros.geometry.se3 import invert, make_T, transform_points
from dsmnet_ros.pipeline.information import NORMAL_NEIGHBOURS, align, prepare_target

#: coarse stage: yaw offsets (deg) tried around the prior when the prior alone does not verify
COARSE_YAWS_DEG = (0.0, -10.0, 10.0, -25.0, 25.0)


@dataclass
class LoopCandidate:
    """A verified loop: T_old_new is the relative pose of keyframe ``new`` in ``old``'s frame."""

    old: int
    new: int
    T_old_new: np.ndarray
    information: np.ndarray
    inlier_ratio: float
    residual_m: float


class LoopDetector:
    """Keeps path lengths and proposes verified loop closures for new keyframes."""

    def __init__(self, config: GraphConfig) -> None:
        self.config = config
        self._path_m: list[float] = []
        self._last_try = -10**9
        self.attempts = 0
        self.verified = 0
        self.input_kept = 0  # verified loops that measured the input's relative pose (input test)
        self.skipped = 0  # attempts skipped after an agreed loop (graph.loop_agreed_skip_keyframes)
        self._agreed: list[tuple[int, int]] = []  # (new, old) of recent loops the graph agreed with

    def reset(self) -> None:
        self._path_m.clear()
        self._last_try = -10**9
        self.attempts = self.verified = self.input_kept = self.skipped = 0
        self._agreed.clear()

    def note_agreed(self, old: int, new: int) -> None:
        """Loop ``new -> old`` measured what the graph already held: when it is a revisit (at
        least ``loop_coarse_min_path_m`` of path apart), later revisit attempts that pair with the
        same stretch of old keyframes are skipped for ``graph.loop_agreed_skip_keyframes``. Local
        loops a few metres back are never skipped: they tie each keyframe to the map just behind
        it (skipping them took held-out corridor gt+drift from 0.034 to 0.109 m)."""
        if self._path_m[new] - self._path_m[old] < self.config.loop_coarse_min_path_m:
            return
        self._agreed.append((int(new), int(old)))
        self._agreed = self._agreed[-8:]

    def _pairs_with_agreed(self, query: int, old: int) -> bool:
        """A loop ``query -> old`` continues a recent agreed loop: at most
        ``loop_agreed_skip_keyframes`` later, with the old keyframe moved on by about as much."""
        window = self.config.loop_agreed_skip_keyframes
        return window > 0 and any(
            0 < query - new <= window and abs((old - old_prev) - (query - new)) <= self.config.loop_submap_keyframes
            for new, old_prev in self._agreed)

    def add_keyframe(self, T_map_sensor_prev: np.ndarray | None, T_map_sensor: np.ndarray) -> None:
        step = (0.0 if T_map_sensor_prev is None
                else float(np.linalg.norm(T_map_sensor[:3, 3] - T_map_sensor_prev[:3, 3])))
        self._path_m.append((self._path_m[-1] if self._path_m else 0.0) + step)

    def candidate(self, query: int, estimates: np.ndarray) -> int | None:
        """The nearest old keyframe that qualifies as a loop candidate for ``query``, or None."""
        c = self.config
        if not c.loop_closure or query - self._last_try < c.loop_every_keyframes:
            return None
        last_old = query - c.loop_min_gap_keyframes
        if last_old < 0:
            return None
        path = np.asarray(self._path_m[: last_old + 1])
        old_ok = (self._path_m[query] - path) >= c.loop_min_path_m
        if not old_ok.any():
            return None
        d = np.linalg.norm(estimates[: last_old + 1, :3, 3] - estimates[query, :3, 3], axis=1)
        d = np.where(old_ok, d, np.inf)
        # a revisit (far back along the path) comes first: a local loop a few metres back is
        # always nearer, and would otherwise keep the drifted return to an old place from ever
        # being tried
        revisit = (self._path_m[query] - path) >= c.loop_coarse_min_path_m
        d_revisit = np.where(revisit, d, np.inf)
        best = int(np.argmin(d_revisit))
        if d_revisit[best] <= c.loop_radius_m:
            return best
        best = int(np.argmin(d))
        if not d[best] <= c.loop_radius_m:
            return None
        return best

    def try_close(self, query: int, estimates: np.ndarray, clouds,
                  T_input=None) -> LoopCandidate | None:
        """Search, register and verify a loop for keyframe ``query``; ``clouds(i)`` gives keyframe
        i's sensor-frame cloud, ``T_input(i)`` its input pose in the map frame (the odometry's,
        moved by its input segment's offset, :meth:`PoseGraph.T_input`). Returns a verified
        candidate or None.

        The input test (``graph.loop_input_margin``, 0: off): when the input's own relative pose
        of the two keyframes fits the submap about as well as the registration (residual within
        the margin, an inlier ratio at most ``loop_input_inlier_slack`` below), the loop measures
        the input's relative pose instead. The
        input was right over the loop's span, and a long-baseline constraint equal to it keeps a
        chain of registrations from walking away from a good input."""
        old = self.candidate(query, estimates)
        if old is None:
            return None
        self._last_try = query
        coarse = self._path_m[query] - self._path_m[old] >= self.config.loop_coarse_min_path_m
        if coarse and self._pairs_with_agreed(query, old):  # only revisits: local loops always run
            self.skipped += 1
            return None
        self.attempts += 1
        c = self.config
        half = c.loop_submap_keyframes // 2
        members = range(max(0, old - half), min(old + half + 1, query - c.loop_min_gap_keyframes + 1))
        submap = np.concatenate([transform_points(estimates[i], clouds(i).astype(np.float64)) for i in members])
        source = clouds(query).astype(np.float64)
        if len(submap) < 20 or len(source) < 20:
            return None
        # a revisit is also tried from the old keyframe's place (the query's estimated heading):
        # after a drift of several metres, the vehicle is back where it was, not where the
        # drifted estimate puts it
        snap = estimates[query].copy()
        snap[:3, 3] = estimates[old][:3, 3]
        result = self._register(submap, source, estimates[query], coarse=coarse,
                                alternative=snap if coarse else None)
        if result is None:
            return None
        T_map_query, inlier_ratio, residual, information, target = result
        if T_input is not None and c.loop_input_margin > 0:
            T_map_query_input = estimates[old] @ invert(T_input(old)) @ T_input(query)
            a = align(source, T_map_query_input, target, max_distance_m=c.loop_inlier_distance_m,
                      point_sigma_m=c.registration_point_sigma_m, effective_points=c.loop_effective_points)
            if (a.residual_m <= c.loop_input_margin * residual
                    and a.inlier_ratio >= inlier_ratio - c.loop_input_inlier_slack - 1e-9):
                T_map_query, inlier_ratio, residual, information = (
                    T_map_query_input, a.inlier_ratio, a.residual_m, a.information)
                self.input_kept += 1
        self.verified += 1
        T_old_new = invert(estimates[old]) @ T_map_query
        return LoopCandidate(old, query, T_old_new, information, inlier_ratio, residual)

    def _register(self, target_world: np.ndarray, source: np.ndarray, T_init: np.ndarray, *, coarse: bool = True,
                  alternative: np.ndarray | None = None, min_inlier_ratio: float | None = None):
        c = self.config
        min_ratio = c.loop_min_inlier_ratio if min_inlier_ratio is None else min_inlier_ratio
        if len(target_world) < NORMAL_NEIGHBOURS + 1:
            return None  # prepare_target would give None: no loop
        target = None  # the point-to-plane target, built on the first converged hypothesis only
        best = None
        # downsampled clouds, covariances and the KD-tree once for all yaw hypotheses (the numpy
        # small_gicp.align rebuilt them on every try; same result, geometry.gicp_prep)
        target_gicp = gicp_prep.prepare(target_world, c.loop_downsampling_m)
        source_gicp = gicp_prep.prepare(source, c.loop_downsampling_m)
        starts = [T_init] if alternative is None else [T_init, np.asarray(alternative, dtype=np.float64)]
        # each start's scan centre, once: a yaw hypothesis turns the start about it, so that it
        # does not also shift the scan
        centres = [transform_points(start, source).mean(axis=0) for start in starts]
        hypotheses = [(yaw, start, centre) for yaw in (COARSE_YAWS_DEG if coarse else COARSE_YAWS_DEG[:1])
                      for start, centre in zip(starts, centres)]
        for yaw, start, centre in hypotheses:
            R = make_T(_rz(np.radians(yaw)))
            shift = make_T(translation=centre) @ R @ make_T(translation=-centre)
            init = shift @ start
            res = gicp_prep.align(target_gicp, source_gicp, init, max_correspondence_m=c.loop_max_correspondence_m,
                                  max_iterations=30)
            if not res.converged:
                continue
            T = np.array(res.T_target_source, dtype=np.float64)
            if not np.all(np.isfinite(T)):
                continue
            if target is None:
                target = prepare_target(target_world)
                if target is None:
                    return None  # too few target points (checked above; for the type checker)
            a = align(source, T, target, max_distance_m=c.loop_inlier_distance_m,
                      point_sigma_m=c.registration_point_sigma_m,
                      effective_points=c.loop_effective_points)
            if best is None or a.inlier_ratio > best[1]:
                best = (T, a.inlier_ratio, a.residual_m, a.information, target)
            if a.inlier_ratio >= min_ratio and yaw == 0.0:
                break  # a start itself verifies: no coarse search needed
        if best is None or best[1] < min_ratio:
            return None
        return best


def _rz(angle: float) -> np.ndarray:
    ca, sa = np.cos(angle), np.sin(angle)
    return np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
