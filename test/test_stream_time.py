"""pipeline.stream_time: the per-stream stamp rules the core and the node share (issue 12)."""
from __future__ import annotations

import numpy as np
from pipeline_scene import make_capture

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.pipeline.core import RefinerCore
from dsmnet_ros.pipeline.stream_time import StreamClock

MS = 1_000_000


def _passthrough_core(n_frames: int, points_per_frame: int):
    """A passthrough core and a synthetic capture for it (the stamp rules, not the poses)."""
    config = RefinerConfig()
    config.backend.name = "passthrough"
    return RefinerCore(config), make_capture(n_frames, points_per_frame=points_per_frame)


def _feed(clock: StreamClock, stamps) -> list[str]:
    return [clock.judge(s).kind for s in stamps]


def test_stamp_zero_negative_and_order():
    clock = StreamClock(jump_back_ns=1000 * MS)
    assert _feed(clock, [0, -5, 1000 * MS, 1100 * MS, 1100 * MS, 1050 * MS]) == \
        ["bad_stamp", "bad_stamp", "first", "ok", "out_of_order", "out_of_order"]


def test_transport_gap_counts_the_missing_messages_once_the_period_is_known():
    clock = StreamClock(jump_back_ns=1000 * MS)
    stamps = [1000 * MS + 100 * MS * i for i in range(10)]
    assert all(clock.judge(s).missing == 0 for s in stamps)
    assert clock.period_ns == 100 * MS
    verdict = clock.judge(stamps[-1] + 400 * MS)  # three messages never came
    assert verdict.kind == "ok" and verdict.missing == 3
    assert clock.judge(stamps[-1] + 520 * MS).missing == 0  # jitter is not a gap


def test_short_loop_and_jump_back_by_periods_reset_jitter_does_not():
    clock = StreamClock(jump_back_ns=1000 * MS)
    loop = [1000 * MS + 100 * MS * i for i in range(8)]  # 0.7 s: shorter than jump_back
    assert _feed(clock, loop) == ["first"] + ["ok"] * 7
    assert clock.judge(loop[0]).kind == "loop"  # back to the start: a bag loop
    assert _feed(clock, loop[1:]) == ["ok"] * 7
    assert clock.judge(loop[-1] - 50 * MS).kind == "out_of_order"  # half a period: reordering
    for i in range(8, 20):
        clock.judge(1000 * MS + 100 * MS * i)
    assert clock.judge(1000 * MS + 100 * MS * 19 - 600 * MS).kind == "loop"  # 6 periods back
    fresh = StreamClock(jump_back_ns=1000 * MS)
    assert _feed(fresh, [5000 * MS, 4990 * MS, 5000 * MS]) == ["first", "out_of_order", "out_of_order"]


def test_core_loop_with_the_other_stream_lagging_resets_once():
    """The odometry loops first while clouds of the old pass are still queued (a slow cloud
    callback): those stale clouds are dropped, the new pass goes on, one reset only."""
    core, capture = _passthrough_core(30, 600)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    for i in range(20):
        core.add_odometry(s[i], T[i])
        core.add_cloud(s[i], clouds[i])
    for i in range(20, 30):
        core.add_odometry(s[i], T[i])
    for i in range(12):  # the loop, on odometry first
        core.add_odometry(s[i], T[i])
    for i in range(20, 30):  # the old pass's clouds, late
        core.add_cloud(s[i], clouds[i])
    for i in range(12):
        core.add_cloud(s[i], clouds[i])
    assert core.counters.resets == 1, core.drain_events()
    assert core.counters.drops["out_of_order"] == 10
    assert core.trajectory()[0][0] == s[0]


def test_clouds_the_transport_dropped_itself_are_not_counted_again_as_transport_gaps():
    """The node's full queue drops the oldest cloud and counts it (queue_full); the gap it leaves
    in the cloud stream must not be counted a second time as a transport loss. A gap nobody
    noted still is one."""
    core, capture = _passthrough_core(40, 400)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    for i in range(40):
        core.add_odometry(s[i], T[i])
    noted, unnoted = {15, 16, 17}, {30}
    for i in range(40):
        if i in noted:
            core.note_skipped("cloud", s[i])
        if i in noted or i in unnoted:
            continue
        core.add_cloud(s[i], clouds[i])
    drops = core.counters.drops
    assert drops.get("transport_gap", 0) == 1, drops  # cloud 30 only
    assert core._skipped_ns["cloud"] == []  # consumed, not kept for later gaps
    try:
        core.note_skipped("points", s[0])
    except ValueError as err:
        assert "'points'" in str(err)
    else:
        raise AssertionError("an unknown stream name was accepted")


def test_a_long_run_of_clouds_the_transport_dropped_is_not_a_jump_ahead():
    """A worker behind its input drops the oldest queued clouds for seconds on end (queue_full,
    noted with note_skipped): the next cloud taken is more than 20 periods after the last cloud
    the core saw, but the noted stamps fill the gap, so it is the stream going on, not a stamp
    far ahead of it (the 10-minute node run dropped a good cloud after each such run as
    'ahead of the stream'). An unnoted gap that long still is held as ahead."""
    core, capture = _passthrough_core(80, 300)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    assert s[1] - s[0] == 100 * MS
    for i in range(80):
        core.add_odometry(s[i], T[i])
    for i in range(10):
        core.add_cloud(s[i], clouds[i])
    for i in range(10, 35):  # 2.5 s of clouds dropped by the transport, each noted
        core.note_skipped("cloud", s[i])
    for i in range(35, 45):
        core.add_cloud(s[i], clouds[i])
    drops = core.counters.drops
    assert drops.get("bad_stamp", 0) == 0 and drops.get("transport_gap", 0) == 0, drops
    assert core.counters.frames_in == 20 and core._skipped_ns["cloud"] == []
    for i in (46, 47, 49):  # a gap noted but for one cloud (48): that one was lost in transport
        core.note_skipped("cloud", s[i])
    core.add_cloud(s[50], clouds[50])
    assert core.counters.drops.get("transport_gap", 0) == 2, core.counters.drops  # 45 and 48
    core.add_cloud(s[75], clouds[75])  # 2.5 s on, nothing noted: held as ahead
    assert core.counters.drops.get("bad_stamp", 0) == 1, core.counters.drops


def test_content_drops_leave_no_transport_gap_and_odometry_must_be_a_rigid_pose():
    """A cloud with no finite points, an odometry pose with NaNs or with a block that is not a
    rotation: each is dropped for what it holds and counted once, not again as a gap."""
    core, capture = _passthrough_core(40, 400)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    for i in range(40):
        pose = T[i].copy()
        if i == 20:
            pose[0, 0] = np.nan
        if i == 25:
            pose[:3, :3] *= 1.3  # a scaled rotation
        if i == 26:
            pose[:3, :3] = -pose[:3, :3]  # a reflection
        core.add_odometry(s[i], pose)
        cloud = np.full_like(clouds[i], np.nan) if i in (15, 30) else clouds[i]
        core.add_cloud(s[i], cloud)
    drops = core.counters.drops
    assert drops["empty"] == 2 and drops["malformed"] == 3, drops
    assert drops["transport_gap"] == 0, drops


def test_one_stamp_far_ahead_is_dropped_but_a_stream_that_goes_on_from_it_is_a_jump():
    clock = StreamClock(jump_back_ns=1000 * MS)
    stamps = [1000 * MS + 100 * MS * i for i in range(12)]
    assert _feed(clock, stamps) == ["first"] + ["ok"] * 11
    # a driver's garbage time, 11 days ahead, then the stream as before: dropped, no reset
    assert clock.judge(stamps[-1] + 10**15).kind == "ahead"
    verdict = clock.judge(stamps[-1] + 100 * MS)
    assert verdict.kind == "ok" and verdict.missing == 0
    assert clock.newest_ns == stamps[-1] + 100 * MS
    # a real jump: 30 s of silence, then the stream goes on from there: one message is lost
    resumed = stamps[-1] + 30_000 * MS
    assert clock.judge(resumed).kind == "ahead"
    verdict = clock.judge(resumed + 100 * MS)
    assert verdict.kind == "ok" and verdict.missing == 0  # a pause is not 300 lost messages
    assert clock.judge(resumed + 200 * MS).kind == "ok"
    # a short gap stays a transport gap
    assert clock.judge(resumed + 600 * MS).missing == 3


def test_the_core_keeps_its_map_through_one_garbage_stamp():
    core, capture = _passthrough_core(40, 400)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    for i in range(40):
        core.add_odometry(s[i], T[i])
        core.add_cloud(s[i], clouds[i])
        if i == 20:
            core.add_odometry(int(s[i]) + 10**15, T[i])  # 11 days ahead
            core.add_cloud(int(s[i]) + 10**15, clouds[i])
    core.flush()
    assert core.counters.resets == 0, "one bad stamp reset the state"
    assert core.counters.drops["bad_stamp"] == 2 and core.counters.drops["transport_gap"] == 0
    assert core.counters.frames_in == 41 and len(core.trajectory()[0]) == core.counters.keyframes
