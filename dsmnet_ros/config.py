"""One typed configuration tree for the refiner (node and offline tools alike).

The tree is a set of dataclasses rooted at :class:`RefinerConfig`. Each leaf field is made by
:func:`dsmnet_ros.options.leaf` and carries its description and its admissible range
(``metadata``): the one source of the validation, of the YAML/dotted-key loading and of the ROS
``ParameterDescriptor``s the node declares (``nodes/parameters.py``). Names flatten to dotted ROS
parameter names::

    keyframes.min_translation_m   window.size   backend.name   backend.gicp.max_iterations

The sections are the dataclass-valued fields of :class:`RefinerConfig` (:data:`SECTIONS`), found
by walking it, so a new section or leaf needs no list edited. Backend options are the options
dataclasses registered in :mod:`dsmnet_ros.pipeline.backend`, made of the same leaves; they live
under ``backend.<name>.<field>``.

YAML files may be plain nested mappings or the ROS 2 parameter-file form
(``<node>: {ros__parameters: {...}}``), so ``config/refiner.yaml`` serves both
``--params-file`` and :func:`load_config`.

Validation happens in one place, :meth:`RefinerConfig.validate`, and raises
:class:`~dsmnet_ros.errors.ConfigError` naming the dotted field and its value.
"""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dsmnet_ros.errors import ConfigError, InputFileError
from dsmnet_ros.options import check_leaf, coerce, is_leaf, leaf

#: the leaf maker of this module's sections (:func:`dsmnet_ros.options.leaf`)
_leaf = leaf


@dataclass
class FramesConfig:
    """Frame ids of the outputs and how to read the input cloud's frame."""

    map_frame: str = _leaf("map", "frame of the refined outputs (cloud, map, path, odometry)")
    odom_frame: str = _leaf("odom", "frame of the input odometry (its header.frame_id when empty)")
    sensor_frame: str = _leaf("", "child frame of the output odometry; empty: the input's child_frame_id")
    cloud_frame: str = _leaf(
        "auto", "frame of input clouds: 'sensor', 'odom', or 'auto' (odom frame, odometry child "
        "frame, or brought there by an extrinsic; else dropped as drops.frame; docs/NODE.md Frames)",
        choices=("auto", "sensor", "odom"))
    cloud_extrinsic: str = _leaf(
        "", "T_child_cloud by hand, 'x y z roll pitch yaw' (m, rad): brings clouds whose frame is "
        "neither the odometry frame nor its child frame into the child frame (instead of "
        "/tf_static); empty: none", read_only=True)


@dataclass
class InputConfig:
    """Subscriptions and the bounded input queue."""

    reliability: str = _leaf("reliable", "QoS reliability of the inputs: 'reliable' (default) loses "
                             "nothing a reliable publisher sends (replays, large clouds) but gets "
                             "nothing from a best-effort one (many drivers): set 'best_effort' then",
                             choices=("best_effort", "reliable"), read_only=True)
    qos_depth: int = _leaf(50, "QoS history depth of the cloud subscription (odometry gets 10x, "
                           "at least 100)", lo=1, hi=1000, read_only=True)
    cloud_queue_size: int = _leaf(20, "clouds waiting for the worker (2 s at 10 Hz); the oldest "
                                  "is dropped when full",
                                  lo=1, hi=10000)
    odom_queue_size: int = _leaf(2000, "odometry messages waiting for the worker (drop-oldest)",
                                 lo=1, hi=100000)
    min_range_m: float = _leaf(0.0, "points closer to the sensor are discarded", lo=0.0, hi=1000.0)
    max_range_m: float = _leaf(100.0, "points farther from the sensor are discarded", lo=0.01, hi=10000.0)
    deskew: bool = _leaf(False, "deskew clouds with their per-point times (needs a time field)")


@dataclass
class SyncConfig:
    """Matching clouds to odometry by stamp."""

    tolerance_s: float = _leaf(0.05, "a cloud may take the nearest odometry pose within this time "
                               "when it is not bracketed by two poses", lo=0.0, hi=10.0)
    max_gap_s: float = _leaf(0.5, "two odometry poses farther apart than this are a gap: no "
                             "interpolation across it", lo=0.001, hi=60.0)
    max_pending_clouds: int = _leaf(50, "clouds waiting for odometry newer than their stamp "
                                    "(drop-oldest)", lo=1, hi=10000)
    odom_history_s: float = _leaf(10.0, "odometry kept for matching, behind the newest pose",
                                  lo=0.1, hi=3600.0)
    time_jump_back_s: float = _leaf(1.0, "a stamp this far behind the newest one is a time jump "
                                    "(bag loop): the state resets; smaller regressions are "
                                    "dropped as out of order", lo=0.0, hi=3600.0)


@dataclass
class KeyframeConfig:
    """Keyframe selection and per-keyframe downsampling."""

    min_translation_m: float = _leaf(0.5, "a frame is a keyframe once the sensor moved this far "
                                     "from the last keyframe", lo=0.0, hi=1000.0)
    min_rotation_deg: float = _leaf(10.0, "... or turned this much", lo=0.0, hi=360.0)
    max_interval_s: float = _leaf(2.0, "... or this much time passed (0 disables)", lo=0.0, hi=3600.0)
    voxel_size_m: float = _leaf(0.1, "voxel size of the keyframe cloud (0 keeps every point)",
                                lo=0.0, hi=10.0)
    max_points: int = _leaf(20000, "at most this many points per keyframe (even subsampling)",
                            lo=16, hi=10_000_000)


@dataclass
class WindowConfig:
    """Sliding windows of keyframes."""

    size: int = _leaf(5, "K: keyframes per window", lo=1, hi=100)
    stride: int = _leaf(2, "new keyframes between two windows (K - stride keyframes overlap)",
                        lo=1, hi=100)


@dataclass
class MapConfig:
    """The refined global map."""

    voxel_size_m: float = _leaf(0.1, "voxel size of the global map (points are averaged per voxel)",
                                lo=0.001, hi=100.0)
    max_voxels: int = _leaf(2_000_000, "memory bound: least recently updated voxels are evicted "
                            "beyond this", lo=1000, hi=100_000_000)
    publish_period_s: float = _leaf(2.0, "period of the ~/map publication (0 disables)", lo=0.0, hi=3600.0,
                                    read_only=True)


@dataclass
class OutputConfig:
    """Files, diagnostics and TF."""

    output_dir: str = _leaf("dsmnet_output", "directory of ~/save_map and save_on_shutdown files")
    save_on_shutdown: bool = _leaf(False, "write map.ply and trajectory.tum when the node stops")
    publish_tf: bool = _leaf(True, "broadcast map->odom on /tf at every odometry message", read_only=True)
    publish_surface: bool = _leaf(True, "publish ~/surface (the backends' fused window surfaces) with ~/map")
    diagnostics_period_s: float = _leaf(1.0, "period of /diagnostics (0 disables)", lo=0.0, hi=3600.0,
                                        read_only=True)
    log_throttle_s: float = _leaf(5.0, "minimum seconds between two warnings of one kind", lo=0.0, hi=3600.0)
    shutdown_drain_s: float = _leaf(10.0, "on SIGINT/SIGTERM, wait up to this long for the queued "
                                    "input to be processed before saving (the rest is dropped)",
                                    lo=0.0, hi=3600.0)
    diagnostics_window: int = _leaf(100, "/diagnostics WARN when more than drop_warn_fraction of the "
                                    "last this many inputs were dropped", lo=1, hi=100000)
    drop_warn_fraction: float = _leaf(0.1, "fraction of dropped inputs (over diagnostics_window) that "
                                      "turns /diagnostics to WARN", lo=0.0, hi=1.0)
    stall_timeout_s: float = _leaf(10.0, "/diagnostics ERROR when input arrives but nothing was "
                                   "processed for this long", lo=0.1, hi=3600.0)


@dataclass
class GraphConfig:
    """The pose graph over all keyframes (gtsam iSAM2; :mod:`dsmnet_ros.pipeline.graph`)."""

    odom_covariance: str = _leaf(
        "auto", "odometry factor sigmas: 'auto' uses the Odometry messages' pose covariance when "
        "it is set (its growth between keyframes), 'ignore' always uses the odom_sigma_* model",
        choices=("auto", "ignore"))
    odom_sigma_trans_m: float = _leaf(0.01, "odometry step translation sigma: floor per keyframe step",
                                      lo=1e-6, hi=100.0)
    odom_sigma_trans_per_m: float = _leaf(0.03, "... plus this fraction of the distance travelled",
                                          lo=0.0, hi=10.0)
    odom_sigma_rot_deg: float = _leaf(0.1, "odometry step rotation sigma: floor per keyframe step (deg)",
                                      lo=1e-6, hi=180.0)
    odom_sigma_rot_per_deg: float = _leaf(0.03, "... plus this fraction of the angle turned",
                                          lo=0.0, hi=10.0)
    odom_sigma_rot_deg_per_m: float = _leaf(0.1, "... plus this many degrees per metre travelled",
                                            lo=0.0, hi=100.0)
    anchor_sigma_m: float = _leaf(0.05, "every keyframe is also softly anchored to its input pose: "
                                  "translation sigma at the start", lo=1e-6, hi=1e6)
    anchor_per_m: float = _leaf(0.01, "... growing by at most this fraction of the path travelled "
                                "(0 disables the anchors)", lo=0.0, hi=10.0)
    anchor_sigma_deg: float = _leaf(0.5, "... rotation sigma at the start (deg)", lo=1e-6, hi=180.0)
    anchor_deg_per_m: float = _leaf(0.1, "... growing by at most this many degrees per metre", lo=0.0, hi=100.0)
    anchor_min_per_m: float = _leaf(0.002, "... the anchors' growth never below this fraction per metre",
                                    lo=0.0, hi=10.0)
    anchor_min_deg_per_m: float = _leaf(0.02, "... nor below this many degrees per metre", lo=0.0, hi=100.0)
    anchor_heading_lever: float = _leaf(
        1.0, "the anchors' translation sigma also grows by this x the heading drift rate x path^2 / 2 "
        "(the position error a drifting heading integrates to; 0: linear growth only)", lo=0.0, hi=100.0)
    anchor_drift_factor: float = _leaf(3.0, "the anchors loosen this many times faster than the input is "
                                       "seen to drift against the registrations (their mean step error)",
                                       lo=0.0, hi=1000.0)
    anchor_kernel_k: float = _leaf(2.0, "Cauchy kernel width of the anchors (whitened units): an "
                                   "input pose many sigmas off pulls little", lo=0.01, hi=1000.0)
    anchor_white_kernel_k: float = _leaf(
        5.0, "... the Cauchy kernel width of a drift-free input's anchors (whitened units): "
        "Gaussian within a few sigmas, while a stall or a jump many sigmas off pulls little",
        lo=0.01, hi=1000.0)
    anchor_white_correlation: float = _leaf(
        -0.25, "the input counts as drift-free (white per-pose noise) when its step errors against "
        "the registrations have a lag-1 autocorrelation at most this (white noise: -0.5); its "
        "anchors then stop growing with the path", lo=-1.0, hi=1.0)
    anchor_white_min_samples: int = _leaf(12, "... judged on at least this many consecutive steps",
                                          lo=2, hi=100000)
    anchor_white_min_m: float = _leaf(
        0.003, "... and when its per-pose noise is at least this (smaller step errors are the "
        "registrations' own, not evidence); a drift-free input's anchors are twice its measured "
        "noise, never tighter than this", lo=1e-6, hi=100.0)
    anchor_white_min_deg: float = _leaf(0.03, "... their rotation sigma never tighter than this (deg)",
                                        lo=1e-6, hi=180.0)
    anchor_white_sigma_factor: float = _leaf(
        1.0, "... a drift-free input's anchors are this many times its measured per-pose noise",
        lo=0.01, hi=100.0)
    anchor_white_max_bias_t: float = _leaf(
        3.0, "... and when the mean of its step errors on every axis is within this many standard "
        "errors of zero (a steady bias is drift)", lo=0.0, hi=1000.0)
    anchor_white_refute_loops: int = _leaf(
        2, "a drift-free input is refuted by this many accepted loop closures that each measure the "
        "input's relative pose far off (graph.anchor_white_refute_*): its anchors then loosen with "
        "the path like a drifting input's, the earlier ones too, for the rest of the run (0: off)",
        lo=0, hi=1000)
    anchor_white_refute_m: float = _leaf(
        0.2, "... far off: more than this (m), and more than anchor_white_refute_sigmas times the "
        "drift-free anchors' sigma", lo=0.0, hi=1000.0)
    anchor_white_refute_deg: float = _leaf(1.0, "... or turned more than this (deg), likewise",
                                           lo=0.0, hi=180.0)
    anchor_white_refute_sigmas: float = _leaf(10.0, "... the sigmas of the drift-free anchors it must "
                                              "exceed as well", lo=0.0, hi=1000.0)
    anchor_gated_fraction: float = _leaf(
        0.0, "an input counts as drift-free, anchored at graph.anchor_white_min_m / _deg, when the "
        "quality gate found its pose fitting better than the registration's on at least this "
        "fraction of the last 4 x anchor_white_min_samples keyframes (at least that many): a "
        "precise input leaves the registrations too few steps to judge it by (0: off)", lo=0.0, hi=1.0)
    odom_kernel_k: float = _leaf(3.0, "Huber kernel width of the odometry factors (whitened units; "
                                 "0: Gaussian)", lo=0.0, hi=1000.0)
    prior_sigma_m: float = _leaf(1e-3, "prior on the first keyframe (it defines the map frame)",
                                 lo=1e-9, hi=100.0)
    prior_sigma_deg: float = _leaf(1e-2, "... its rotation sigma (deg)", lo=1e-9, hi=180.0)
    registration_point_sigma_m: float = _leaf(
        0.03, "per-correspondence noise of a registration factor's point-to-plane Hessian", lo=1e-5, hi=10.0)
    registration_effective_points: float = _leaf(
        200.0, "independent correspondences a registration is worth (its Hessian is scaled to "
        "this many: beam rings and one-sided views make neighbouring points' errors correlated)",
        lo=1.0, hi=1e6)
    registration_sigma_min_m: float = _leaf(0.002, "no registration direction is trusted beyond this "
                                            "translation sigma", lo=1e-6, hi=10.0)
    registration_sigma_min_deg: float = _leaf(0.02, "... nor beyond this rotation sigma (deg)",
                                              lo=1e-6, hi=90.0)
    registration_degenerate_sigma_m: float = _leaf(
        0.02, "a registration direction pinned worse than this translation sigma is degenerate "
        "(a corridor's axis): it gets no information, the odometry keeps it", lo=1e-5, hi=100.0)
    registration_degenerate_sigma_deg: float = _leaf(
        1.0, "... or worse than this rotation sigma (deg)", lo=1e-5, hi=180.0)
    registration_degenerate_ratio: float = _leaf(
        0.05, "... or, for translation, whose information is below this fraction of the best "
        "translation direction's (0.05: a sigma 4.5x worse; a corridor's axis)", lo=0.0, hi=1.0)
    registration_degenerate_ratio_rot: float = _leaf(
        0.0, "... the same test for rotation directions (0: off). Rotations differ by their lever "
        "arms: in a corridor, roll (the cross-section) is pinned 50-100x less than yaw (the walls' "
        "length) and still to ~0.2 deg, so a ratio test there throws away a measured roll", lo=0.0, hi=1.0)
    registration_max_points: int = _leaf(
        2500, "a keyframe's points used (evenly subsampled) for its registration information and "
        "the gate's residuals", lo=50, hi=1_000_000)
    registration_max_distance_m: float = _leaf(
        0.5, "correspondence distance of the registration Hessian and of the consistency gate",
        lo=1e-4, hi=100.0)
    registration_kernel: str = _leaf("cauchy", "robust kernel of registration and loop factors",
                                     choices=("cauchy", "huber", "none"))
    registration_kernel_k: float = _leaf(3.0, "kernel width of registration factors (whitened units)",
                                         lo=0.01, hi=100.0)
    gate: bool = _leaf(True, "quality gate: a keyframe's registration factor is dropped when its "
                       "refined pose fits the other keyframes worse (point-to-plane) than its prior")
    gate_margin: float = _leaf(1.0, "the gate accepts a refined pose whose residual is below "
                               "margin x the prior's", lo=0.1, hi=10.0)
    gate_support_sigma: float = _leaf(
        5.0, "along each direction of its information, a registration step more than this many "
        "odometry sigmas from the odometry's must be supported by the scan: see "
        "gate_support_gain (0: off)", lo=0.0, hi=1e6)
    gate_support_gain: float = _leaf(
        0.9, "... its residual must be below this fraction of the residual with the odometry's "
        "value in that direction, or the direction's information is dropped (the odometry keeps "
        "it): a large correction the scan does not prefer is a registration in a wrong basin (a "
        "16-beam corridor scan that slid back onto its own rings), not a drift", lo=0.0, hi=1.0)
    loop_closure: bool = _leaf(True, "search, verify and add loop-closure factors")
    loop_radius_m: float = _leaf(10.0, "a keyframe within this distance of an old one is a loop candidate",
                                 lo=0.0, hi=1000.0)
    loop_min_gap_keyframes: int = _leaf(6, "... at least this many keyframes older", lo=1, hi=1_000_000)
    loop_min_path_m: float = _leaf(3.0, "... and at least this much path travelled since", lo=0.0, hi=1e6)
    loop_every_keyframes: int = _leaf(2, "search for a loop at most once per this many keyframes",
                                      lo=1, hi=100000)
    loop_submap_keyframes: int = _leaf(5, "the old keyframes (centred on the candidate) a loop "
                                       "candidate is registered against", lo=1, hi=100)
    loop_max_correspondence_m: float = _leaf(2.0, "GICP correspondence distance of loop registration",
                                             lo=1e-4, hi=100.0)
    loop_downsampling_m: float = _leaf(0.25, "GICP downsampling of loop registration", lo=0.0, hi=10.0)
    loop_coarse_min_path_m: float = _leaf(
        30.0, "the coarse stage (yaw offsets) is tried only for a candidate at least this much path "
        "older: a true revisit, whose prior may have drifted; a local loop a few metres back has "
        "not, and its registration is tried once from the prior", lo=0.0, hi=1e6)
    loop_inlier_distance_m: float = _leaf(0.2, "a verified loop has its points within this distance "
                                          "of the submap ...", lo=1e-5, hi=100.0)
    loop_min_inlier_ratio: float = _leaf(0.6, "... for at least this fraction of them", lo=0.0, hi=1.0)
    loop_input_margin: float = _leaf(
        1.02, "a verified loop measures the input's own relative pose instead of its registration "
        "when that fits the old keyframes' submap with a residual within this factor of the "
        "registration's (the input was right over the loop: 0 disables) ...",
        lo=0.0, hi=100.0)
    loop_input_inlier_slack: float = _leaf(
        0.02, "... and an inlier ratio at most this much below the registration's (GICP's own optimum "
        "often holds a point or two more within the inlier distance while fitting worse)", lo=0.0, hi=1.0)
    loop_effective_points: float = _leaf(200.0, "independent correspondences a verified loop "
                                         "registration (against a submap) is worth", lo=1.0, hi=1e6)
    loop_max_chi2: float = _leaf(30.0, "a loop is removed again when, once absorbed, it raises the "
                                 "error of the other factors by more than this (gtsam error units, "
                                 "half the chi-square)", lo=0.0, hi=1e9)
    loop_iterations: int = _leaf(4, "iSAM2 iterations after adding a loop factor", lo=1, hi=50)
    loop_agreed_skip_keyframes: int = _leaf(
        0, "after a loop that measured what the graph already held (graph.loop_agreed_error), the "
        "revisit's next loop attempts are skipped for this many keyframes while they pair with the "
        "same stretch of old keyframes: a drive that keeps revisiting closed, consistent loops "
        "there over and over (0: never skip)", lo=0, hi=1_000_000)
    loop_agreed_error: float = _leaf(
        3.0, "... a loop counts as agreed when its measurement was within this whitened error "
        "(sigmas of its own information) of the graph's estimate before it was added", lo=0.0, hi=1e6)
    relocate: bool = _leaf(True, "re-localise a keyframe whose input pose jumped (a jump or a stall "
                           "of the odometry stack): it is registered with a wide search against "
                           "the keyframes before it, and when that verifies, the odometry step "
                           "into it is replaced and the input's later poses are re-based")
    relocate_trigger: float = _leaf(0.7, "a keyframe without a registration factor is re-localised "
                                    "when its inlier ratio (graph.loop_inlier_distance_m) against "
                                    "the keyframes before it is below this fraction of its "
                                    "predecessor's", lo=0.0, hi=1.0)
    relocate_min_factor: float = _leaf(2.0, "a re-localisation holds when its inlier ratio is at least "
                                       "this many times the keyframe's at its estimate ...", lo=1.0, hi=100.0)
    relocate_min_fraction: float = _leaf(0.4, "... and at least this fraction of its predecessor's (a "
                                         "stall's keyframe is far from the keyframes before it, and "
                                         "overlaps them less) ...", lo=0.0, hi=1.0)
    relocate_velocity_tolerance: float = _leaf(
        0.3, "... and it agrees with the constant-velocity prediction from the two keyframes before "
        "(the graph's poses, which did not jump): within this fraction of the predicted motion, plus "
        "graph.loop_max_correspondence_m and 10 deg", lo=0.0, hi=10.0)
    relocate_step_sigma: float = _leaf(
        10.0, "a keyframe whose registration factor (through the gate and the support test) has a step "
        "error against the odometry more than this many spreads off the step errors before it (their "
        "median and 1.4826 x MAD, at least half the odometry sigma) is re-localised by that "
        "registration when it lies where the keyframes before it were heading: the backend bridged "
        "a jump of the input (0 disables)", lo=0.0, hi=1e6)
    relocate_spike_keyframes: int = _leaf(
        3, "a re-localisation that undoes one at most this many keyframes before (the input jumped "
        "away and came back: a glitch) rejoins the input segment from before the glitch instead of "
        "starting a new one (0: never)", lo=0, hi=1000)
    relocate_submap_keyframes: int = _leaf(5, "the keyframes before it a keyframe is re-localised "
                                           "against", lo=1, hi=100)
    relinearize_threshold: float = _leaf(0.01, "iSAM2 relinearisation threshold", lo=1e-6, hi=10.0)
    extra_iterations: int = _leaf(1, "extra iSAM2 iterations per update", lo=0, hi=20)
    refuse_translation_m: float = _leaf(0.02, "a keyframe whose optimised pose moved this far since it "
                                        "was fused is re-fused into the map", lo=0.0, hi=100.0)
    refuse_rotation_deg: float = _leaf(0.2, "... or turned this much (deg)", lo=0.0, hi=180.0)
    refuse_max_keyframes: int = _leaf(
        12, "at most this many moved keyframes are re-fused per window, the most moved first (0: "
        "all): a loop closure that moves the whole trajectory straightens the map over the next "
        "windows instead of stalling one; the end of input (refine-bag, save_map) re-fuses the rest",
        lo=0, hi=1_000_000)
    refuse_max_keyframes_behind: int = _leaf(
        1, "while the node's worker is behind (half its cloud queue or more waiting, until it is "
        "down to one cloud), at most this "
        "many moved keyframes are re-fused per window (0: none), so that registration keeps pace "
        "with the input; the map catches up when the worker is idle, and at a save. Poses are not "
        "affected. Offline (refine-bag, the benchmark) nothing is ever behind", lo=0, hi=1_000_000)


#: values of the top-level ``profile`` leaf (config/profiles/<name>.yaml, 'auto' chooses one)
PROFILE_CHOICES = ("auto", "object", "vehicle")

#: gicp, not dsmnet: with the shipped weights the dsmnet backend degrades maps that odometry got
#: right (vehicle scale, GICP priors: ATE 0.01 -> 0.93 m; docs/RESULTS.md), so it is opt-in,
#: one parameter away (backend.name: dsmnet), until a model that beats the raw map ships.
DEFAULT_BACKEND = "gicp"


@dataclass
class BackendConfig:
    """The refinement backend and the options of each backend (``backend.<name>.<field>``)."""

    name: str = _leaf(DEFAULT_BACKEND, "refinement backend: dsmnet, gicp, passthrough, mls, balm")
    options: dict[str, Any] = field(default_factory=dict)

    def options_for(self, name: str | None = None) -> Any:
        """The validated options dataclass of backend ``name`` (default: the selected one)."""
        from dsmnet_ros.pipeline.backend import make_options

        name = name or self.name
        current = self.options.get(name)
        if current is None or isinstance(current, Mapping):
            return make_options(name, current)
        return current


@dataclass
class RefinerConfig:
    """The whole refiner configuration."""

    frames: FramesConfig = field(default_factory=FramesConfig)
    input: InputConfig = field(default_factory=InputConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    map: MapConfig = field(default_factory=MapConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    #: a top-level leaf (ROS parameter ``profile``): named settings for one scale, the files
    #: config/profiles/<name>.yaml; applied by :mod:`dsmnet_ros.pipeline.profiles` (issue 16)
    profile: str = _leaf(
        "auto", "settings profile: 'object' (an object of ~1 m at ~2 m), 'vehicle' (streets, "
        "KITTI-like) or 'auto' (chosen from the first cloud); explicitly set parameters override "
        "the profile's values", choices=PROFILE_CHOICES)

    def validate(self) -> RefinerConfig:
        """Check every leaf's type and range; raise ConfigError naming the first bad one."""
        for name, value, f in iter_leaves(self):
            check_leaf(name, value, f)
        if self.window.stride > self.window.size:
            raise ConfigError(f"window.stride={self.window.stride} exceeds window.size={self.window.size}")
        from dsmnet_ros.pipeline.frames import parse_xyz_rpy  # no import cycle: frames is config-free

        parse_xyz_rpy(self.frames.cloud_extrinsic)
        _check_frames(self)
        if self.input.min_range_m >= self.input.max_range_m:
            raise ConfigError(f"input.min_range_m={self.input.min_range_m} must be below "
                              f"input.max_range_m={self.input.max_range_m}")
        from dsmnet_ros.pipeline.backend import available_backends

        if self.backend.name not in available_backends():
            raise ConfigError(f"backend.name={self.backend.name!r} is unknown; "
                              f"choose from {available_backends()}")
        # the selected backend's options, and every other backend's options the user set
        for name in sorted({self.backend.name, *self.backend.options}):
            self.backend.options_for(name)
        return self


def _check_frames(config: RefinerConfig) -> None:
    """Frame ids tf2 accepts: no whitespace, no leading '/' (ROS 1 style), a non-empty map frame,
    and (with /tf on) a map frame that is not the odometry frame: /tf carries map -> odom."""
    f = config.frames
    for name in ("map_frame", "odom_frame", "sensor_frame"):
        value = getattr(f, name)
        if value.startswith("/"):
            raise ConfigError(f"frames.{name}={value!r}: tf2 frame ids cannot start with '/' "
                              f"(use {value.lstrip('/')!r})")
        if any(c.isspace() for c in value):
            raise ConfigError(f"frames.{name}={value!r}: a frame id cannot contain whitespace")
    if not f.map_frame:
        raise ConfigError("frames.map_frame is empty: the refined outputs need a frame (e.g. 'map')")
    if config.output.publish_tf and f.map_frame == f.odom_frame:
        raise ConfigError(f"frames.map_frame and frames.odom_frame are both {f.map_frame!r}: /tf "
                          "carries map_frame -> odom_frame, so they must differ (or set "
                          "output.publish_tf false)")


#: the sections: the dataclass-valued fields of RefinerConfig (``backend`` among them)
SECTIONS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RefinerConfig)
                                  if not is_leaf(f) and dataclasses.is_dataclass(f.default_factory))
#: top-level names of the tree: the sections and the top-level leaves (``profile``)
TOP_LEVEL_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RefinerConfig)
                                         if is_leaf(f) or f.name in SECTIONS)


def iter_leaves(config: RefinerConfig) -> list[tuple[str, Any, dataclasses.Field]]:
    """(dotted name, value, dataclass field) of every leaf but the backend options, in the tree's
    order: each section's leaves (``backend.name`` included), then the top-level leaves."""
    out = []
    for f in dataclasses.fields(RefinerConfig):
        value = getattr(config, f.name)
        if f.name in SECTIONS:
            out += [(f"{f.name}.{g.name}", getattr(value, g.name), g) for g in dataclasses.fields(value) if is_leaf(g)]
        elif is_leaf(f):
            out.append((f.name, value, f))
    return out


def config_from_dict(values: Mapping[str, Any]) -> RefinerConfig:
    """Build and validate a config from a nested or dotted mapping (unknown keys raise)."""
    flat = flatten(values)
    config = RefinerConfig()
    apply_flat(config, flat)
    return config.validate()


def apply_flat(config: RefinerConfig, flat: Mapping[str, Any]) -> RefinerConfig:
    """Set dotted ``section.field`` / ``backend.<name>.<field>`` values on ``config`` in place.

    Types are coerced (int -> float) but ranges are not checked: call validate() afterwards.
    """
    top = {f.name: f for f in dataclasses.fields(RefinerConfig) if is_leaf(f)}
    for key, value in flat.items():
        parts = key.split(".")
        if key in top:
            setattr(config, key, coerce(value, top[key]))
            continue
        if parts[0] == "backend" and len(parts) == 3:
            opts = config.backend.options.setdefault(parts[1], {})
            if not isinstance(opts, dict):
                opts = dataclasses.asdict(opts)
                config.backend.options[parts[1]] = opts
            opts[parts[2]] = value
            continue
        if len(parts) != 2 or parts[0] not in SECTIONS:
            raise ConfigError(f"unknown config key {key!r}")
        sub = getattr(config, parts[0])
        fields = {f.name: f for f in dataclasses.fields(sub) if is_leaf(f)}
        if parts[1] not in fields:
            raise ConfigError(f"unknown config key {key!r}; {parts[0]} has {sorted(fields)}")
        setattr(sub, parts[1], coerce(value, fields[parts[1]]))
    return config


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> {dotted name: leaf value}. Dotted keys pass through unchanged."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def to_flat(config: RefinerConfig, *, backends: list[str] | None = None) -> dict[str, Any]:
    """Config -> {dotted name: value}, including ``backend.<name>.<field>`` of ``backends``
    (default: the selected backend only)."""
    out = {name: value for name, value, _ in iter_leaves(config)}
    for name in backends if backends is not None else [config.backend.name]:
        options = config.backend.options_for(name)
        for f in dataclasses.fields(options):
            out[f"backend.{name}.{f.name}"] = getattr(options, f.name)
    return out


def load_config(path: str | os.PathLike[str], node_name: str = "refiner") -> RefinerConfig:
    """Read a YAML config (plain or ROS ``ros__parameters`` form) and validate it."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as err:
        raise InputFileError(f"config file {p} is not valid YAML: {err}") from err
    if not isinstance(data, Mapping):
        raise InputFileError(f"config file {p}: top level must be a mapping, got {type(data).__name__}")
    return config_from_dict(ros_parameters_section(data, node_name))


def ros_parameters_section(data: Mapping[str, Any], node_name: str = "refiner") -> Mapping[str, Any]:
    """The ``ros__parameters`` mapping of ``node_name`` (or ``/**``), or ``data`` itself."""
    for key in (node_name, f"/{node_name}", "/**"):
        section = data.get(key)
        if isinstance(section, Mapping) and "ros__parameters" in section:
            return section["ros__parameters"] or {}
    return data
