"""The factor-graph back end: one gtsam iSAM2 pose graph over every keyframe.

Variables: ``x_i = T_map_sensor`` of keyframe ``i`` (``gtsam.symbol('x', i)``), one per keyframe
since the last reset. Factors (see docs/NODE.md, "The pose graph", for the picture):

* a prior on the first keyframe (it defines the map frame: ``T_map_sensor_0 = T_odom_sensor_0``);
* *odometry* ``between(x_{i-1}, x_i)``: the input stack's relative motion, with sigmas from the
  Odometry message's covariance when it is set (``graph.odom_covariance``), otherwise configured
  sigmas that grow with the distance and the angle travelled;
* *registration* ``between(x_i, x_j)``: a backend's refined relative pose inside a window, with
  the information matrix of its alignment (a registration Hessian, see
  :func:`dsmnet_ros.pipeline.information.alignment_information`) and a robust kernel;
* *loop closure* ``between(x_old, x_new)``: a verified registration of a revisiting keyframe
  against the stored keyframes around an old one (:mod:`dsmnet_ros.pipeline.loops`), robust.

Everything a caller adds is buffered in one small ``NonlinearFactorGraph`` and one ``Values`` of
new variables, handed to ``isam.update()`` by :meth:`PoseGraph.update` and then cleared (the
gtsam Pose3ISAM2 pattern). Tangent vectors follow gtsam's Pose3 order ``[rx, ry, rz, tx, ty, tz]``
with right perturbations ``T @ exp(xi)``, so a 6x6 information matrix of a registration of frame
``j`` (perturbed on the right, in its own frame) is the information of ``between(x_i, x_j)``.

Loop factors are added one at a time after the other new factors, and each is tested: when the
graph has absorbed it, the error of all the other factors must not rise by more than
``graph.loop_max_chi2`` (a chi-square test of the loop against the odometry and registrations).
A loop that fails is removed again (``rejected_loops``), so one wrong closure never bends the map.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.config import GraphConfig
from dsmnet_ros.geometry.se3 import invert, log_se3_batch, orthonormalize, rotation_angle_deg


def _gtsam():
    import gtsam  # heavy import (34 MB wheel): only when a graph is built

    return gtsam


def key(index: int) -> int:
    """The gtsam key of keyframe ``index``."""
    return int(_gtsam().symbol("x", int(index)))


def segment_key(segment: int) -> int:
    """The gtsam key of input segment ``segment`` >= 1 (its offset, see :meth:`PoseGraph.relocate`)."""
    return int(_gtsam().symbol("s", int(segment)))


def pose3(T: np.ndarray):
    gtsam = _gtsam()
    T = orthonormalize(np.asarray(T, dtype=np.float64))
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy())


def matrix(pose) -> np.ndarray:
    return np.asarray(pose.matrix(), dtype=np.float64)


def odometry_sigmas(T_prev_curr: np.ndarray, config: GraphConfig) -> np.ndarray:
    """(6,) sigmas ``[rot rad x3, trans m x3]`` of an odometry step from the configured model:
    a floor plus a fraction of the distance and the angle travelled."""
    step_m = float(np.linalg.norm(T_prev_curr[:3, 3]))
    step_deg = rotation_angle_deg(T_prev_curr[:3, :3])
    sigma_t = config.odom_sigma_trans_m + config.odom_sigma_trans_per_m * step_m
    sigma_r = np.radians(config.odom_sigma_rot_deg + config.odom_sigma_rot_per_deg * step_deg
                         + config.odom_sigma_rot_deg_per_m * step_m)
    return np.array([sigma_r] * 3 + [sigma_t] * 3, dtype=np.float64)


#: the least sigma (m, rad) a reported pose covariance may give an odometry step: the bottom of
#: graph.odom_sigma_trans_m's range. A stack that reports 1e-20 (or 0 plus rounding) would give
#: information near 1e40, and iSAM2 fails on the system (IndeterminateSystemException).
MIN_COVARIANCE_SIGMA = 1e-6


def sigmas_from_covariances(cov_prev: np.ndarray | None, cov_curr: np.ndarray | None) -> np.ndarray | None:
    """(6,) gtsam-order sigmas of one step from two ROS pose covariances (6x6, ``[x y z rx ry rz]``).

    Dead-reckoning stacks report a covariance that grows along the path; its growth between two
    keyframes is the step's uncertainty. A stack that reports a constant covariance gives no
    growth; its per-message covariance is then taken as the step's. ``None`` when neither is
    usable (all zero, negative or non-finite), so the configured model applies. No sigma is
    below :data:`MIN_COVARIANCE_SIGMA`.
    """
    if cov_curr is None:
        return None
    diag_curr = np.diag(np.asarray(cov_curr, dtype=np.float64).reshape(6, 6))
    if not np.all(np.isfinite(diag_curr)) or not np.all(diag_curr > 0):
        return None
    variances = diag_curr
    if cov_prev is not None:
        diag_prev = np.diag(np.asarray(cov_prev, dtype=np.float64).reshape(6, 6))
        growth = diag_curr - diag_prev
        if np.all(np.isfinite(growth)) and np.all(growth > 0):
            variances = growth
    ros_sigmas = np.maximum(np.sqrt(variances), MIN_COVARIANCE_SIGMA)
    return np.concatenate([ros_sigmas[3:], ros_sigmas[:3]])


def clamp_information(information: np.ndarray, config: GraphConfig) -> np.ndarray:
    """Symmetrise a 6x6 information matrix and bound its eigenvalues per block: no direction is
    trusted more than ``registration_sigma_min_*``; the weakest may go down to ~0 (odometry wins)."""
    info = 0.5 * (np.asarray(information, dtype=np.float64) + np.asarray(information, dtype=np.float64).T)
    w, V = np.linalg.eigh(info)
    # a 6x6 eigenbasis mixes rotation and translation: bound each eigenvalue by the block its
    # eigenvector mostly lies in
    rot_share = np.sum(V[:3] ** 2, axis=0)
    is_rot = rot_share > 0.5
    max_rot = 1.0 / np.radians(config.registration_sigma_min_deg) ** 2
    max_trans = 1.0 / config.registration_sigma_min_m ** 2
    cap = np.where(is_rot, max_rot, max_trans)
    w = np.minimum(w, cap)
    # degeneracy: a direction the scan pins worse than the degenerate sigma carries no
    # information at all (its registration estimate is where the optimiser happened to stop,
    # and such errors add up from keyframe to keyframe); the odometry alone decides it
    min_rot = 1.0 / np.radians(config.registration_degenerate_sigma_deg) ** 2
    min_trans = 1.0 / config.registration_degenerate_sigma_m ** 2
    # ... and so is one far weaker than the best direction of its kind (a scale-free test: the
    # eigenvalue ratio, as in LOAM-style degeneracy detection)
    # (rotations are compared by their own ratio, off by default: their information scales with
    # the squared lever arm, so a well-measured roll in a long corridor is 1-3% of its yaw)
    best_rot = w[is_rot].max() if is_rot.any() else 0.0
    best_trans = w[~is_rot].max() if (~is_rot).any() else 0.0
    floor = np.where(is_rot, np.maximum(min_rot, config.registration_degenerate_ratio_rot * best_rot),
                     np.maximum(min_trans, config.registration_degenerate_ratio * best_trans))
    # "no information" is 1e-8 of the strongest direction, not 0: gtsam factors the matrix
    # (Cholesky), and a condition number beyond ~1e12 turns the noise model into rounding noise
    tiny = 1e-8 * max(float(w.max()), 1e-12)
    w = np.where(w < floor, tiny, np.maximum(w, tiny))
    return (V * w) @ V.T


def project_measurement(T_measured: np.ndarray, T_predicted: np.ndarray, information: np.ndarray) -> np.ndarray:
    """The measured relative pose with its unmeasured part replaced by the prediction.

    A registration says nothing along its degenerate directions (their information was zeroed
    by :func:`clamp_information`), yet its pose has *some* value there: where the optimiser
    stopped, e.g. a corridor scan slid along the axis. Left in, that value leaks into the other
    directions through the pose's rotation. So the measurement is ``T_pred @ exp(P xi)``, with
    ``xi = log(T_pred^-1 T_meas)`` and ``P`` the projection onto the informed eigen-directions.
    """
    gtsam = _gtsam()
    xi = np.asarray(gtsam.Pose3.Logmap(pose3(invert(T_predicted) @ T_measured)), dtype=np.float64).reshape(6)
    w, V = np.linalg.eigh(0.5 * (information + information.T))
    informed = V[:, w > 1e-6 * max(float(w.max()), 1e-12)]
    xi = informed @ (informed.T @ xi)
    return T_predicted @ matrix(gtsam.Pose3.Expmap(xi))


@dataclass
class LoopFactor:
    """One loop closure factor kept in the graph (for reporting)."""

    old: int
    new: int
    T_old_new: np.ndarray
    information: np.ndarray
    factor_index: int = -1
    whitened_error: float = float("nan")
    chi2_rise: float = float("nan")
    #: whitened error of the measurement against the graph's estimate before it was added: a
    #: loop under a few sigmas measured what the graph already held (``graph.loop_agreed_*``)
    prior_error: float = float("nan")


@dataclass
class GraphStats:
    keyframes: int = 0
    odometry_factors: int = 0
    registration_factors: int = 0
    loop_factors: int = 0
    rejected_loops: int = 0
    updates: int = 0
    last_update_s: float = 0.0
    loops: list[LoopFactor] = field(default_factory=list)


class PoseGraph:
    """iSAM2 over all keyframes. Indices are dense, 0..N-1, in insertion order."""

    def __init__(self, config: GraphConfig) -> None:
        gtsam = _gtsam()
        self.config = config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(config.relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._estimates: list[np.ndarray] = []  # (4, 4) per keyframe: latest estimate/prediction
        self._T_odom: list[np.ndarray] = []
        self._cov: list[np.ndarray | None] = []
        self._odom_sigmas: list[np.ndarray | None] = []  # (6,) sigmas of the odometry factor into each keyframe
        self._pending_loops: list[LoopFactor] = []
        self._n_factors = 0  # factors handed to iSAM2 so far (indices for removal)
        self._path_m = 0.0  # odometry path length so far
        # (keyframe, input pose in its segment's odom frame, sigmas, Cauchy k, factor index, segment)
        self._anchors: list[tuple[int, np.ndarray, np.ndarray, float, int, int]] = []
        # the anchors stacked as arrays for _anchor_error (None: rebuild; cleared on every change)
        self._anchor_arrays: tuple[np.ndarray, ...] | None = None
        self._odom_factor: list[int] = []  # per keyframe: the index of the odometry factor into it (-1: none)
        self._step_factors: dict[int, list[int]] = {}  # keyframe j: registration factors between j-1 and j
        self._step_measured: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # j: (T_{j-1,j}, information)
        # input segments: the input is split where it jumped (relocate); segment 0 is the map
        # frame itself, segment m >= 1 has an offset variable s_m (T_map_odom of that stretch of
        # the input), and the anchors of its keyframes are between(s_m, x_k) = T_odom_k
        self._segment: list[int] = []  # per keyframe
        self._segment_T: list[np.ndarray] = [np.eye(4)]  # latest estimate of each offset
        self.relocations: list[tuple[int, int, np.ndarray]] = []  # (i, j, offset the input got)
        self._dropped: set[int] = set()  # keyframes whose input was dropped as a glitch (drop_input)
        # keyframe j: (factor index, i, T_i_j, the scan's own clamped information) of its relocation
        self._relocation_factor: dict[int, tuple[int, int, np.ndarray, np.ndarray]] = {}
        self._white = False  # the input was recognised as drift-free
        # loop closures refuted that (anchor_white_refute_*): drifting anchors from then on
        self._drift_proven = False
        self._refuting_loops = 0  # accepted loops that measured a drift-free input far off
        self._path_at: list[float] = []  # per keyframe: the odometry path length up to it (m)
        # the last 4 x anchor_white_min_samples keyframes, in order: whether the gate found the
        # input fitting better than the registration
        self._gated: collections.deque[bool] = collections.deque(maxlen=4 * config.anchor_white_min_samples)
        self._discrepancies: list[np.ndarray] = []  # odometry-vs-registration step errors (6,)
        self._discrepancy_next: list[bool] = []  # whether the next entry is the following step
        self._discrepancy_of: dict[int, int] = {}  # keyframe j: its step's entry in _discrepancies
        self._last_discrepancy_index = -10
        self.jitter_correlation = float("nan")
        self.stats = GraphStats()
        self._registration_kernel = self._kernel(config.registration_kernel, config.registration_kernel_k)
        self._anchor_kernel = self._kernel("cauchy", config.anchor_kernel_k)
        self._white_anchor_kernel = self._kernel("cauchy", config.anchor_white_kernel_k)
        self._odometry_kernel = (self._kernel("huber", config.odom_kernel_k)
                                 if config.odom_kernel_k > 0 else None)

    @staticmethod
    def _kernel(name: str, k: float):
        gtsam = _gtsam()
        if name == "cauchy":
            return gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        if name == "huber":
            return gtsam.noiseModel.mEstimator.Huber.Create(k)
        return None

    def _robust(self, base, kernel):
        if kernel is None:
            return base
        return _gtsam().noiseModel.Robust.Create(kernel, base)

    def __len__(self) -> int:
        return len(self._estimates)

    def _add(self, factor) -> int:
        """Buffer a factor; returns the index iSAM2 will give it (factors are numbered in the
        order they are handed over, and the buffer is handed over whole)."""
        index = self._n_factors + self._graph.size()
        self._graph.add(factor)
        return index

    # ---- building ----------------------------------------------------------------------------
    def add_keyframe(self, T_odom_sensor: np.ndarray, covariance: np.ndarray | None = None) -> int:
        """A new keyframe with its odometry pose; returns its index. Its initial estimate is the
        previous keyframe's estimate moved by the odometry step (the prediction)."""
        gtsam = _gtsam()
        T_odom_sensor = np.asarray(T_odom_sensor, dtype=np.float64)
        index = len(self._estimates)
        # the input segment of the keyframe before (a re-localisation may rejoin an older one)
        segment = self._segment[-1] if self._segment else 0
        sig = None
        if index == 0:
            T_init = T_odom_sensor.copy()
            sig = np.array([np.radians(self.config.prior_sigma_deg)] * 3 + [self.config.prior_sigma_m] * 3)
            self._add(gtsam.PriorFactorPose3(key(0), pose3(T_init), gtsam.noiseModel.Diagonal.Sigmas(sig)))
            self._odom_factor.append(-1)
        else:
            step = invert(self._T_odom[-1]) @ T_odom_sensor
            T_init = self._estimates[-1] @ step
            sig = None
            if self.config.odom_covariance == "auto":
                sig = sigmas_from_covariances(self._cov[-1], covariance)
            if sig is None:
                sig = odometry_sigmas(step, self.config)
            # robust too: a stack's failure (a jump, a stall) is one step many sigmas off, and
            # then the registrations decide it
            odom_noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(sig), self._odometry_kernel)
            self._odom_factor.append(
                self._add(gtsam.BetweenFactorPose3(key(index - 1), key(index), pose3(step), odom_noise)))
            self.stats.odometry_factors += 1
            self._path_m += float(np.linalg.norm(step[:3, 3]))
            c = self.config
            if c.anchor_per_m > 0:
                # the input's own pose, as a weak absolute prior whose sigma grows with the path:
                # a drift-free input keeps registrations from walking away from it, a drifting
                # one lets them correct it (a loose spring per keyframe, not a constraint)
                anchor, white = self._anchor_sigmas()
                if white and not self._white:
                    # the input was just recognised as drift-free: anchor the keyframes before
                    # too, so that what the registrations walked off early comes back
                    self._white = True
                    for earlier in (e for e in range(1, index) if e not in self._dropped):
                        self._add_anchor(earlier, self._T_odom[earlier], anchor, white=True,
                                         segment=self._segment[earlier])
                self._add_anchor(index, T_odom_sensor, anchor, white=white, segment=segment)
        self._values.insert(key(index), pose3(T_init))
        self._estimates.append(orthonormalize(T_init))
        self._T_odom.append(T_odom_sensor.copy())
        self._segment.append(segment)
        self._cov.append(None if covariance is None else np.asarray(covariance, dtype=np.float64).reshape(6, 6))
        self._odom_sigmas.append(None if index == 0 else np.asarray(sig, dtype=np.float64))
        self._path_at.append(self._path_m)
        self.stats.keyframes += 1
        return index

    def _add_anchor(self, index: int, T_input: np.ndarray, sigmas: np.ndarray, *, white: bool,
                    segment: int = 0) -> None:
        """Buffer an anchor of keyframe ``index`` at its input pose ``T_input`` (in its
        segment's odom frame)."""
        gtsam = _gtsam()
        base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        # drifting input: an input that failed outright (a jump, a stall) is far outside the
        # anchor's sigma, and then pulls little. Drift-free input: its poses are right on
        # average, however far a chain of registrations has walked from them, so the kernel is
        # wide (Gaussian within anchor_white_kernel_k sigmas); a stall or a jump in an
        # otherwise drift-free input is still many times that off, and pulls little
        k = self.config.anchor_white_kernel_k if white else self.config.anchor_kernel_k
        noise = self._robust(base, self._white_anchor_kernel if white else self._anchor_kernel)
        if segment == 0:
            factor = gtsam.PriorFactorPose3(key(index), pose3(T_input), noise)
        else:
            factor = gtsam.BetweenFactorPose3(segment_key(segment), key(index), pose3(T_input), noise)
        self._anchors.append((index, np.asarray(T_input, dtype=np.float64).copy(), sigmas, k, self._add(factor),
                              segment))
        self._anchor_arrays = None

    def drift_rates(self) -> tuple[float, float]:
        """(translation fraction per metre, degrees per metre) the anchors loosen by.

        The input's drift as the registrations see it: the mean (not the spread) of its step
        errors ``d_k``, per metre travelled, times ``anchor_drift_factor``, between the floors
        ``anchor_min_*`` and the caps ``anchor_per_m`` / ``anchor_deg_per_m``. Until
        ``anchor_white_min_samples`` steps are seen, the caps.
        """
        c = self.config
        d = self._discrepancies
        if len(d) < c.anchor_white_min_samples or self._path_m <= 0:
            return c.anchor_per_m, c.anchor_deg_per_m
        recent = np.array(d[-4 * c.anchor_white_min_samples:])
        step_m = max(self._path_m / max(len(self._T_odom) - 1, 1), 1e-6)
        bias_t = float(np.linalg.norm(recent[:, 3:].mean(axis=0))) / step_m
        bias_deg = float(np.degrees(np.linalg.norm(recent[:, :3].mean(axis=0)))) / step_m
        k = c.anchor_drift_factor
        return (float(np.clip(k * bias_t, c.anchor_min_per_m, c.anchor_per_m)),
                float(np.clip(k * bias_deg, c.anchor_min_deg_per_m, c.anchor_deg_per_m)))

    def _anchor_sigmas(self) -> tuple[np.ndarray, bool]:
        """(6,) sigmas of the next input anchor, and whether the input is drift-free.

        By default they grow with the path, as fast as the input is seen to drift
        (:meth:`drift_rates`). When the input looks drift-free (:attr:`input_jitter`: its step
        errors against the registrations alternate in sign, as white per-pose noise does, lag-1
        autocorrelation <= ``anchor_white_correlation``), the anchor is the input's own noise
        level and stops growing: the input is then right on average, and a chain of
        registrations must not walk away from it.
        """
        c = self.config
        sigmas = self._drift_sigmas(self._path_m, *self.drift_rates())
        sigma_r, sigma_t = float(sigmas[0]), float(sigmas[3])
        jitter = self.input_jitter
        if jitter is None and self._gated_precise():
            # the input fits the scans better than the registrations on most keyframes: too
            # precise for its step errors to be measured; anchored at the floor
            jitter = (0.0, 0.0)
        if self._drift_proven:
            jitter = None  # loop closures measured its drift (_refutes_white)
        if jitter is not None:
            jitter_t, jitter_r = jitter
            sigma_t = min(sigma_t, max(c.anchor_white_min_m, c.anchor_white_sigma_factor * jitter_t))
            sigma_r = min(sigma_r, max(np.radians(c.anchor_white_min_deg), c.anchor_white_sigma_factor * jitter_r))
        return np.array([sigma_r] * 3 + [sigma_t] * 3), jitter is not None

    def _is_white(self, anchor: tuple) -> bool:
        """Whether an entry of ``_anchors`` is a drift-free input's anchor: told by its kernel
        width (``anchor_white_kernel_k``; with both widths set equal, every anchor counts)."""
        return anchor[3] == self.config.anchor_white_kernel_k

    def _drift_sigmas(self, path_m: float, rate_t: float, rate_deg: float) -> np.ndarray:
        """(6,) sigmas of a drifting input's anchor ``path_m`` metres along the path."""
        c = self.config
        sigma_t = c.anchor_sigma_m + rate_t * path_m
        sigma_r = np.radians(c.anchor_sigma_deg + rate_deg * path_m)
        # a heading that drifts by rate_deg per metre moves the position by its integral, which
        # grows with the square of the path: the translation anchors loosen that fast too
        sigma_t += c.anchor_heading_lever * np.radians(rate_deg) * path_m ** 2 / 2.0
        return np.array([sigma_r] * 3 + [sigma_t] * 3)

    def _refutes_white(self, loop: LoopFactor) -> bool:
        """Whether an accepted loop closure measures a drift-free input far off
        (``anchor_white_refute_*``): its relative pose against the input's between the same two
        keyframes (one input segment, neither dropped). A drift-free input is right on average
        everywhere, so a revisit finds it off by its per-pose noise; a drifting one is off by
        what it drifted between the visits. The drift test of the step errors cannot tell a
        drifting input from white registration noise once the keyframes are irregular (every
        other cloud dropped by a node that falls behind: KISS-ICP on the revisiting street drive
        was taken for drift-free, its anchors then held each lap where it had drifted, ATE
        0.16 -> 0.86 m)."""
        c = self.config
        if (not self._white or c.anchor_white_refute_loops <= 0 or not self.same_segment(loop.old, loop.new)
                or loop.old in self._dropped or loop.new in self._dropped):
            return False
        newest = next((a[2] for a in reversed(self._anchors) if self._is_white(a)), None)
        if newest is None:
            return False
        sigma_r, sigma_t = float(newest[0]), float(newest[3])
        T_input = invert(self.T_input(loop.old)) @ self.T_input(loop.new)
        xi = np.asarray(_gtsam().Pose3.Logmap(pose3(invert(T_input) @ loop.T_old_new))).reshape(6)
        off_m, off_rad = float(np.linalg.norm(xi[3:])), float(np.linalg.norm(xi[:3]))
        return (off_m > max(c.anchor_white_refute_m, c.anchor_white_refute_sigmas * sigma_t)
                or off_rad > max(np.radians(c.anchor_white_refute_deg), c.anchor_white_refute_sigmas * sigma_r))

    def _revoke_white(self) -> None:
        """Loop closures refuted the drift-free input: every drift-free anchor is replaced by a
        drifting input's (sigmas growing with its keyframe's path, at the drift rates now), and
        later anchors are drifting ones too."""
        self._white = False
        self._drift_proven = True
        rates = self.drift_rates()
        old = self._anchors
        self._anchors = [a for a in old if not self._is_white(a)]
        self._anchor_arrays = None
        remove = []
        for anchor in filter(self._is_white, old):
            index, T_input, _, _, factor_index, segment = anchor
            remove.append(factor_index)
            self._add_anchor(index, T_input, self._drift_sigmas(self._path_at[index], *rates), white=False,
                             segment=segment)
        self._hand_over(remove, iterations=self.config.loop_iterations)

    @property
    def drift_proven(self) -> bool:
        """Whether loop closures refuted a drift-free input (``anchor_white_refute_*``)."""
        return self._drift_proven

    def note_registration(self, j: int, *, gated: bool) -> None:
        """Record whether the quality gate found keyframe ``j``'s input pose fitting its window
        better than the registration's (``graph.anchor_gated_fraction``); each new keyframe
        once, in order."""
        self._gated.append(bool(gated))

    def _gated_precise(self) -> bool:
        """Whether the gate found the input better than the registrations on at least
        ``anchor_gated_fraction`` of the last ``4 x anchor_white_min_samples`` keyframes."""
        c = self.config
        if c.anchor_gated_fraction <= 0:
            return False
        return (len(self._gated) >= c.anchor_white_min_samples
                and float(np.mean(self._gated)) >= c.anchor_gated_fraction)

    @property
    def input_jitter(self) -> tuple[float, float] | None:
        """(translation m, rotation rad) per-pose noise of a drift-free input, or None.

        From the discrepancies ``d_k`` between the odometry's and the registrations' relative
        motion of consecutive keyframes: for an input with white per-pose noise ``n_k``,
        ``d_k = n_{k+1} - n_k`` has lag-1 autocorrelation -0.5 and ``std(n) = std(d) / sqrt(2)``;
        a drifting input gives uncorrelated or positively correlated ``d_k``.
        """
        c = self.config
        d = self._discrepancies
        if len(d) < c.anchor_white_min_samples:
            return None
        recent = np.array(d[-4 * c.anchor_white_min_samples:])
        consecutive = np.array(self._discrepancy_next[-4 * c.anchor_white_min_samples:])
        a, b = recent[consecutive], np.roll(recent, -1, axis=0)[consecutive]
        if len(a) < c.anchor_white_min_samples // 2:
            return None
        centred_a, centred_b = a - a.mean(axis=0), b - b.mean(axis=0)
        trans, rot = slice(3, 6), slice(0, 3)
        # judged on the rotation: its registration is never left to the odometry (a corridor's
        # axis is a translation), so its errors are the input's (measured on training seeds:
        # corridor + white noise -0.65, GICP odometry +0.34, gt+drift +0.55)
        num = float(np.sum(centred_a[:, rot] * centred_b[:, rot]))
        den = float(np.sqrt(np.sum(centred_a[:, rot] ** 2) * np.sum(centred_b[:, rot] ** 2)))
        rho = num / den if den > 0 else 0.0
        self.jitter_correlation = rho
        # the sign pattern admits an input as drift-free; once admitted, only a steady bias (below)
        # takes it out again: registration noise comparable to the input's (a good stack on a
        # street) pulls the correlation towards 0, and the later keyframes then got a drifting
        # input's loose anchors (train street#3 gt+small: ATE 0.016 -> 0.048 m, F -0.040)
        if rho > c.anchor_white_correlation and not self._white:
            return None
        # a steady bias is drift, whatever the sign pattern: registrations whose own errors are
        # per keyframe (each registered to the window's union) alternate too, and hid a constant
        # yaw drift of 0.15 deg per step behind a correlation of -0.38. White pose noise
        # telescopes: the mean of its step errors is far inside their spread / sqrt(n)
        spread = recent.std(axis=0) / np.sqrt(len(recent))
        seen = spread > 1e-12
        if np.any(np.abs(recent.mean(axis=0))[seen] > c.anchor_white_max_bias_t * spread[seen]):
            return None
        jitter_t = float(np.sqrt(np.mean(np.sum(recent[:, trans] ** 2, axis=1)) / 3.0 / 2.0))
        jitter_r = float(np.sqrt(np.mean(np.sum(recent[:, :3] ** 2, axis=1)) / 3.0 / 2.0))
        if jitter_t < c.anchor_white_min_m:
            # step errors far below the anchors' own floor: the registrations were too weak to
            # see the input's errors (their unmeasured parts are the odometry's), not evidence
            # of a drift-free input
            return None
        return jitter_t, jitter_r

    def set_initial(self, index: int, T_map_sensor: np.ndarray) -> bool:
        """Start keyframe ``index`` (not yet handed to iSAM2) from ``T_map_sensor`` instead of its
        odometry prediction: the refined pose a registration factor is about to be added for.

        Linearising a robust factor far from its measurement makes the kernel treat a correct
        but large correction as an outlier; starting at the measurement leaves the decision to
        the odometry and registration information. False when the keyframe is already in iSAM2.
        """
        k = key(index)
        if not self._values.exists(k):
            return False
        self._values.update(k, pose3(T_map_sensor))
        self._estimates[index] = orthonormalize(np.asarray(T_map_sensor, dtype=np.float64))
        return True

    def odometry_sigmas_of(self, index: int) -> np.ndarray | None:
        """(6,) sigmas (rotation first) of the odometry factor into keyframe ``index``."""
        sigmas = self._odom_sigmas[index]
        return None if sigmas is None else sigmas.copy()

    def step_tangent(self, i: int, j: int, T_i_j: np.ndarray) -> np.ndarray:
        """``log(T_odom_i_j^-1 T_i_j)``: a relative pose as a (6,) tangent vector (rotation
        first) at the odometry's step from ``i`` to ``j``."""
        gtsam = _gtsam()
        T_odom_i_j = invert(self._T_odom[i]) @ self._T_odom[j]
        return np.asarray(gtsam.Pose3.Logmap(pose3(invert(T_odom_i_j) @ np.asarray(T_i_j, dtype=np.float64))),
                          dtype=np.float64).reshape(6)

    def step_from_tangent(self, i: int, j: int, xi: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`step_tangent`."""
        gtsam = _gtsam()
        return invert(self._T_odom[i]) @ self._T_odom[j] @ matrix(gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)))

    def add_registration(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> np.ndarray:
        """A robust between(x_i, x_j) factor from a backend's refined relative pose; returns the
        measurement as added (its degenerate part replaced by the prediction)."""
        gtsam = _gtsam()
        info = clamp_information(information, self.config)
        # the prediction of x_i^-1 x_j: the odometry's own relative motion (estimates of keyframes
        # not yet handed to iSAM2 may have been moved to their registration by set_initial)
        T_odom_i_j = invert(self._T_odom[i]) @ self._T_odom[j]
        T_i_j = project_measurement(T_i_j, T_odom_i_j, info)
        if j == i + 1:  # the input's step error against this registration (input_jitter)
            d = self.step_tangent(i, j, T_i_j)
            if self._discrepancies:
                self._discrepancy_next[-1] = self._last_discrepancy_index == i
            self._discrepancies.append(d)
            self._discrepancy_next.append(False)
            self._discrepancy_of[j] = len(self._discrepancies) - 1
            self._last_discrepancy_index = j
        noise = self._robust(gtsam.noiseModel.Gaussian.Information(info), self._registration_kernel)
        index = self._add(gtsam.BetweenFactorPose3(key(i), key(j), pose3(T_i_j), noise))
        if j == i + 1:
            self._step_factors.setdefault(j, []).append(index)
            self._step_measured[j] = (T_i_j.copy(), info.copy())
        self.stats.registration_factors += 1
        return T_i_j

    def registered_step(self, j: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(T_{j-1,j}, information, outlier score) of the latest registration factor of the step
        into keyframe ``j``. The score is how far its step error against the odometry lies from
        the step errors of the steps before (their median), in units of their spread (1.4826 x
        MAD per axis, at least half the odometry factor's sigma), the largest over the six axes:
        white pose noise and drift give every step a similar error, a jump gives one step a far
        larger one. None when the step has no registration factor or no odometry factor any more,
        or fewer than ``anchor_white_min_samples`` steps came before."""
        if j not in self._step_measured or self._odom_factor[j] < 0 or self._odom_sigmas[j] is None:
            return None
        position = self._discrepancy_of.get(j)
        if position is None or position < self.config.anchor_white_min_samples:
            return None
        before = np.array(self._discrepancies[max(0, position - 4 * self.config.anchor_white_min_samples):position])
        T_i_j, info = self._step_measured[j]
        xi = self.step_tangent(j - 1, j, T_i_j)
        median = np.median(before, axis=0)
        odom_sigmas = self._odom_sigmas[j]
        assert odom_sigmas is not None  # checked above
        spread = np.maximum(1.4826 * np.median(np.abs(before - median), axis=0), 0.5 * odom_sigmas)
        return T_i_j.copy(), info.copy(), float(np.max(np.abs(xi - median) / spread))

    def _spike_base(self, j: int, offset: np.ndarray) -> int | None:
        """The segment to rejoin when re-localising ``j`` at ``offset`` undoes a re-localisation
        at most ``graph.relocate_spike_keyframes`` keyframes before: the input jumped away and
        came back. The offsets must agree within a quarter of that jump (plus 5 cm / 0.5 deg)."""
        n = self.config.relocate_spike_keyframes
        if n <= 0 or not self.relocations:
            return None
        i_prev, j_prev, jump = self.relocations[-1]
        if not 0 < j - j_prev <= n:
            return None
        base = self._segment[i_prev]
        if base >= len(self._segment_T):
            return None
        # compared where the keyframes are, not at the odometry frame's origin (a rotation of an
        # offset moves its origin by the lever arm): j's input pose under the base segment and
        # under the new offset, and j_prev's under its segment before and after its jump
        T_j = self._T_odom[j]
        d = invert(self._segment_T[base] @ T_j) @ offset @ T_j
        T_prev = self._T_odom[j_prev]
        jump = invert(T_prev) @ jump @ T_prev
        jump_m, jump_deg = float(np.linalg.norm(jump[:3, 3])), rotation_angle_deg(jump[:3, :3])
        if (float(np.linalg.norm(d[:3, 3])) <= 0.25 * jump_m + 0.05
                and rotation_angle_deg(d[:3, :3]) <= 0.25 * jump_deg + 0.5):
            return base
        return None

    def return_hypothesis(self, j: int) -> np.ndarray | None:
        """Keyframe ``j``'s input pose (map frame) if the input came back to the segment it
        jumped away from at the latest re-localisation, at most ``graph.relocate_spike_keyframes``
        keyframes before; None when there is none, or ``j`` is in that segment already."""
        n = self.config.relocate_spike_keyframes
        if n <= 0 or not self.relocations:
            return None
        i_prev, j_prev, _ = self.relocations[-1]
        base = self._segment[i_prev]
        if not 0 < j - j_prev <= n or self._segment[j] == base or base >= len(self._segment_T):
            return None
        return self._segment_T[base] @ self._T_odom[j]

    def drop_input(self, m: int, i: int, T_i_m: np.ndarray, sigmas: np.ndarray) -> None:
        """Keyframe ``m``'s input was a glitch: its odometry factor, its anchor and its step's
        registration factors (found from the glitched prior) are removed, and a Gaussian factor
        from keyframe ``i`` at ``T_i_m`` (the motion across the glitch, interpolated) with
        ``sigmas`` (6,) holds it, beside its other registrations and loops."""
        gtsam = _gtsam()
        if self._graph.size() or self._values.size():
            self.update()  # the buffer first: its factors' indices are counted from what iSAM2 holds
        remove = self._detach_step(m)
        remove += [a[4] for a in self._anchors if a[0] == m]
        self._anchors = [a for a in self._anchors if a[0] != m]
        self._anchor_arrays = None
        self._dropped.add(m)
        segment = self._segment[m]
        if segment and not any(a[5] == segment for a in self._anchors):
            # m alone was in its segment (a glitch re-localised, then the input came back): a loose
            # prior keeps the offset variable in iSAM2 (with no factor left, iSAM2 removes it)
            self._add(gtsam.PriorFactorPose3(segment_key(segment), pose3(self._segment_T[segment]),
                                             gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
        if m in self._relocation_factor:
            # its re-localisation filled the directions its scan leaves free with the odometry's
            # value, which was the glitch: only what the scan measured stays
            index, i_r, T_r, scan_info = self._relocation_factor.pop(m)
            remove.append(index)
            if float(np.linalg.eigvalsh(0.5 * (scan_info + scan_info.T)).max()) > 0:
                self._add(gtsam.BetweenFactorPose3(key(i_r), key(m), pose3(T_r),
                                                   gtsam.noiseModel.Gaussian.Information(scan_info)))
        self._add(gtsam.BetweenFactorPose3(key(i), key(m), pose3(np.asarray(T_i_m, dtype=np.float64)),
                                           gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))))
        self._hand_over(remove, iterations=self.config.loop_iterations)

    def _detach_step(self, j: int) -> list[int]:
        """Take the step into keyframe ``j`` out of the graph: returns the factors to remove (its
        odometry factor and the step's registrations), forgets the measured step and zeroes its
        step error in the drift statistics. The caller adds what replaces them."""
        remove = ([] if self._odom_factor[j] < 0 else [self._odom_factor[j]]) + self._step_factors.pop(j, [])
        self._step_measured.pop(j, None)
        self._odom_factor[j] = -1
        if j in self._discrepancy_of:
            self._discrepancies[self._discrepancy_of[j]] = np.zeros(6)
        return remove

    def _hand_over(self, remove: list[int], iterations: int = 0) -> None:
        """Hand the buffered factors and values to iSAM2 while removing the factors ``remove``,
        run ``iterations`` more iSAM2 updates, and refresh every estimate."""
        gtsam = _gtsam()
        self._isam.update(self._graph, self._values, remove)
        self._n_factors += self._graph.size()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        for _ in range(iterations):
            self._isam.update()
        self._refresh()

    def bridge_odometry(self, i: int, j: int) -> None:
        """Replace the odometry factor into keyframe ``j`` by one from keyframe ``i`` (its input's
        step from there, with the configured sigmas of that step), and drop the registrations of
        the step into ``j``: the keyframe between was a glitch of the input, and the step out of
        it carries the glitch back."""
        gtsam = _gtsam()
        if self._graph.size() or self._values.size():
            self.update()
        # the step's registrations too: they were measured against the glitch's pose; and the
        # step out of the glitch is not the input's jitter or drift (kept in the statistics, it
        # loosened the anchors for the rest of the drive: train corridor#3, 0.13 m off a 2 cm input)
        remove = self._detach_step(j)
        step = invert(self._T_odom[i]) @ self._T_odom[j]
        sig = odometry_sigmas(step, self.config)
        noise = self._robust(gtsam.noiseModel.Diagonal.Sigmas(sig), self._odometry_kernel)
        self._odom_factor[j] = self._add(gtsam.BetweenFactorPose3(key(i), key(j), pose3(step), noise))
        self._odom_sigmas[j] = sig
        self._hand_over(remove)

    def relocate(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> np.ndarray:
        """Re-localise keyframe ``j`` (already handed to iSAM2): the input jumped between ``i``
        and ``j`` (a jump or a stall of the odometry stack), and a wide registration measured
        ``T_i_j`` instead. The odometry factor into ``j`` (and any registration of that step,
        which stopped in a wrong basin near the jumped pose) is removed, the registration is added
        as a Gaussian factor (a robust one, linearised at the jumped pose, would call the
        correction an outlier), and the anchors of ``j`` and of every later keyframe are re-based
        by the offset the input jumped by, as are the anchors of keyframes still to come: the
        input is right again after its jump, only shifted. Returns that offset (4, 4)."""
        gtsam = _gtsam()
        if self._graph.size() or self._values.size():
            self.update()  # the buffer first: its factors' indices are counted from what iSAM2 holds
        info = clamp_information(information, self.config)
        scan_info = info.copy()
        T_i_j = np.asarray(T_i_j, dtype=np.float64)
        # where the scan measures the step only weakly (a corridor's axis: clamped to no
        # information), the found step gets the odometry's information: nothing else would hold
        # j there once the odometry factor is gone, and the odometry's own value there is the
        # jumped one (train corridor jumps: 0.13 / 0.16x so, 0.35 / 0.33x with the odometry's value)
        odom_sigmas = self._odom_sigmas[j]
        if odom_sigmas is not None:
            w, V = np.linalg.eigh(0.5 * (info + info.T))
            weak = V[:, w < 1e-6 * max(float(w.max()), 1e-12)]
            if weak.shape[1]:
                odom_info = np.diag(1.0 / odom_sigmas ** 2)
                info = info + weak @ (weak.T @ odom_info @ weak) @ weak.T
        # a new input segment from j on; its offset starts where the measured step from i's
        # input pose puts j's, and is then estimated from all its keyframes' anchors at once
        # (from one step alone it would carry that step's input noise into every later anchor)
        segment = len(self._segment_T)
        offset = orthonormalize(self.T_input(i) @ T_i_j @ invert(self._T_odom[j]))
        back = self._spike_base(j, offset)
        if back is not None:
            # the input came back from a spike (a glitch of a keyframe or a few): j and what
            # follows rejoin the segment before it, whose offset all its anchors pin. A segment
            # of its own would hang on this one registered step alone, and that step's small
            # rotation error swung the rest of the path (train street spikes: 0.3 m by the end)
            segment = back
        # the jump is not the input's jitter or drift: against the re-based input, the step
        # measured here has no error
        remove = self._detach_step(j)
        factor = gtsam.BetweenFactorPose3(key(i), key(j), pose3(T_i_j), gtsam.noiseModel.Gaussian.Information(info))
        self._relocation_factor[j] = (self._add(factor), i, T_i_j.copy(), scan_info)
        old = self._anchors
        self._anchors = [a for a in old if a[0] < j]
        self._anchor_arrays = None
        for anchor in old:
            index, _, sigmas, _, factor_index, _ = anchor
            if index >= j:
                remove.append(factor_index)
                self._add_anchor(index, self._T_odom[index], sigmas, white=self._is_white(anchor), segment=segment)
        for index in range(j, len(self._segment)):
            self._segment[index] = segment
        if back is None:
            self._segment_T.append(offset)
            self._values.insert(segment_key(segment), pose3(offset))
        self._hand_over(remove, iterations=self.config.loop_iterations)
        jump = orthonormalize(self._segment_T[segment] @ invert(self._segment_T[self._segment[i]]))
        self.relocations.append((i, j, jump))
        return jump

    def add_loop(self, old: int, new: int, T_old_new: np.ndarray, information: np.ndarray) -> None:
        """A loop-closure factor, added at the next :meth:`update` after the other new factors,
        and removed again there if it does not agree with the rest of the graph."""
        info = clamp_information(information, self.config)
        T_old_new = project_measurement(np.asarray(T_old_new, dtype=np.float64),
                                        invert(self._estimates[old]) @ self._estimates[new], info)
        self._pending_loops.append(LoopFactor(old, new, T_old_new, info))

    # ---- solving -----------------------------------------------------------------------------
    def update(self) -> None:
        """Hand the buffered factors and values to iSAM2, then refresh every estimate."""
        import time

        gtsam = _gtsam()
        t0 = time.perf_counter()
        if self._graph.size() == 0 and self._values.size() == 0 and not self._pending_loops:
            return
        if self._graph.size() or self._values.size():
            n_new = self._graph.size()
            self._isam.update(self._graph, self._values)
            for _ in range(self.config.extra_iterations):
                self._isam.update()
            self._n_factors += n_new
            self._graph = gtsam.NonlinearFactorGraph()
            self._values = gtsam.Values()
        if self._pending_loops:
            self._add_loops()
        self._refresh()
        self.stats.updates += 1
        self.stats.last_update_s = time.perf_counter() - t0

    def _graph_error(self, estimate) -> float:
        """Error of every factor except the input anchors at ``estimate`` (a loop may pull the
        poses away from a drifting input: that is what it is for; the test is whether it bends
        the odometry and the registrations)."""
        total = float(self._isam.getFactorsUnsafe().error(estimate))
        return total - self._anchor_error(estimate)

    @staticmethod
    def _loop_residual(loop: LoopFactor, estimate) -> np.ndarray:
        """(6,) tangent error ``[rot, trans]`` of ``loop``'s measurement against ``estimate``."""
        gtsam = _gtsam()
        T_old = matrix(estimate.atPose3(key(loop.old)))
        T_new = matrix(estimate.atPose3(key(loop.new)))
        return np.asarray(gtsam.Pose3.Logmap(pose3(invert(loop.T_old_new) @ invert(T_old) @ T_new))).reshape(6)

    def _anchor_error(self, estimate) -> float:
        """The anchors' share of the graph error at ``estimate``, as gtsam counts it (Cauchy of
        width k of each anchor's whitened residual), in one vectorised pass: one by one through
        gtsam it cost 40 ms per call at 550 keyframes, twice per loop closure, and grew with
        the map."""
        if not self._anchors:
            return 0.0
        gtsam = _gtsam()
        rows = np.asarray(gtsam.utilities.extractPose3(estimate), dtype=np.float64)
        keys = np.fromiter(estimate.keys(), dtype=np.uint64, count=int(estimate.size()))
        poses = np.zeros((len(rows), 4, 4))
        poses[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        poses[:, :3, 3] = rows[:, 9:]
        poses[:, 3, 3] = 1.0
        order = np.argsort(keys)

        def rows_of(wanted: np.ndarray) -> np.ndarray:
            at = order[np.searchsorted(keys[order], wanted)]
            if not np.array_equal(keys[at], wanted):
                raise KeyError("an anchored keyframe or segment is not in the estimate")
            return at

        if self._anchor_arrays is None:
            self._anchor_arrays = (np.array([a[0] for a in self._anchors], dtype=np.uint64),
                                   np.stack([a[1] for a in self._anchors]),
                                   np.array([a[5] for a in self._anchors], dtype=np.int64),
                                   np.stack([a[2] for a in self._anchors]),
                                   np.array([a[3] for a in self._anchors], dtype=np.float64))
        index, T_input, segments, sigmas, k = self._anchor_arrays
        if segments.any():
            used = np.unique(segments[segments > 0])
            offsets = dict(zip(used.tolist(), poses[rows_of(np.array([segment_key(m) for m in used],
                                                                     dtype=np.uint64))]))
            T_input = np.stack([offsets[m] @ T if m else T for m, T in zip(segments.tolist(), T_input)])
        T_est = poses[rows_of(key(0) + index)]  # gtsam's symbol: the character in the top byte
        R_in, t_in = T_input[:, :3, :3], T_input[:, :3, 3]
        T_rel = np.zeros_like(T_est)
        T_rel[:, :3, :3] = np.einsum("nji,njk->nik", R_in, T_est[:, :3, :3])
        T_rel[:, :3, 3] = np.einsum("nji,nj->ni", R_in, T_est[:, :3, 3] - t_in)
        T_rel[:, 3, 3] = 1.0
        xi = log_se3_batch(T_rel)
        r2 = np.sum((xi / sigmas) ** 2, axis=1)
        return float(np.sum(0.5 * k * k * np.log1p(r2 / (k * k))))

    def _add_loops(self) -> None:
        """Add the pending loop factors one by one. Each is Gaussian (a robust kernel would ignore
        exactly the large corrections a real loop brings after drift), so each is checked
        instead: the rise of the error of all the *other* factors once the graph has absorbed it
        (a chi-square test, ``graph.loop_max_chi2``). A loop that bends the odometry and the
        registrations beyond their uncertainty is removed again and counted."""
        gtsam = _gtsam()
        for loop in self._pending_loops:
            estimate = self._isam.calculateEstimate()
            err = self._loop_residual(loop, estimate)
            loop.prior_error = float(np.sqrt(max(float(err @ loop.information @ err), 0.0)))
            before = self._graph_error(estimate)
            graph = gtsam.NonlinearFactorGraph()
            graph.add(gtsam.BetweenFactorPose3(key(loop.old), key(loop.new), pose3(loop.T_old_new),
                                               gtsam.noiseModel.Gaussian.Information(loop.information)))
            self._isam.update(graph, gtsam.Values())
            loop.factor_index = self._n_factors
            self._n_factors += 1
            for _ in range(self.config.loop_iterations):
                self._isam.update()
            estimate = self._isam.calculateEstimate()
            err = self._loop_residual(loop, estimate)
            loop_error = 0.5 * float(max(err @ loop.information @ err, 0.0))
            loop.whitened_error = float(np.sqrt(2.0 * loop_error))
            rise = self._graph_error(estimate) - loop_error - before
            loop.chi2_rise = rise
            if rise > self.config.loop_max_chi2:
                self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [loop.factor_index])
                for _ in range(self.config.loop_iterations):
                    self._isam.update()
                self.stats.rejected_loops += 1
            else:
                self.stats.loop_factors += 1
                self.stats.loops.append(loop)
                if self._refutes_white(loop):
                    self._refuting_loops += 1
        self._pending_loops = []
        if self._white and 0 < self.config.anchor_white_refute_loops <= self._refuting_loops:
            self._revoke_white()

    def _refresh(self) -> None:
        """Every estimate from iSAM2 in one vectorised read (gtsam orders 'x' keys by index)."""
        gtsam = _gtsam()
        estimate = self._isam.calculateEstimate()
        for m in range(1, len(self._segment_T)):
            if estimate.exists(segment_key(m)):
                self._segment_T[m] = orthonormalize(matrix(estimate.atPose3(segment_key(m))))
        rows = np.asarray(gtsam.utilities.extractPose3(estimate), dtype=np.float64)
        # gtsam orders keys by symbol: the segments' 's' before the keyframes' 'x'
        rows = rows[len(self._segment_T) - 1:]
        if len(rows) != len(self._estimates):  # not every keyframe handed over yet: read one by one
            for i in range(len(self._estimates)):
                if estimate.exists(key(i)):
                    self._estimates[i] = orthonormalize(matrix(estimate.atPose3(key(i))))
            return
        T = np.zeros((len(rows), 4, 4))
        T[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = rows[:, 9:]
        T[:, 3, 3] = 1.0
        self._estimates = list(T)

    # ---- reading -----------------------------------------------------------------------------
    def estimate(self, index: int) -> np.ndarray:
        """(4, 4) latest estimate of keyframe ``index`` (a prediction until an update)."""
        return self._estimates[index].copy()

    def estimates(self) -> np.ndarray:
        """(N, 4, 4) latest estimates of every keyframe."""
        if not self._estimates:
            return np.zeros((0, 4, 4))
        return np.array(self._estimates)

    @property
    def dropped(self) -> set[int]:
        """Keyframes whose input was dropped as a glitch (:meth:`drop_input`)."""
        return set(self._dropped)

    def same_segment(self, i: int, j: int) -> bool:
        """Whether keyframes ``i`` to ``j`` all lie in one input segment (no re-localisation
        between them)."""
        return len(set(self._segment[i:j + 1])) == 1

    def T_odom(self, index: int) -> np.ndarray:
        return self._T_odom[index].copy()

    def T_input(self, index: int) -> np.ndarray:
        """The input pose of keyframe ``index`` in the map frame as its anchors hold it: the
        odometry's, moved by its input segment's offset (identity until a re-localisation,
        :meth:`relocate`, splits the input)."""
        return self._segment_T[self._segment[index]] @ self._T_odom[index]
