"""The installed refiner and profiles (issue 16): ``-p profile:=...`` and the auto choice on
/diagnostics (key ``profile``), over real DDS."""
from __future__ import annotations

from node_harness import Driver, cloud_xyz, odometry
from ros_helpers import interrupt, start_refiner


def _run(tmp_path, *params: str, frames: int = 0) -> dict[str, str]:
    from dsmnet_ros.sim.capture import simulate_hpmb

    capture = simulate_hpmb("chair", sensor="vlp16", seed=10_000, odometry="gt", n_groups=2)
    tmp_path.mkdir(parents=True, exist_ok=True)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "output.diagnostics_period_s:=0.2",
                         "-p", f"output.output_dir:={tmp_path / 'out'}", *params, log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected(), "refiner never connected"
        for i in range(frames):
            driver.pub_odom.publish(odometry(capture.T_world_sensor_odom[i], int(capture.stamps_ns[i])))
            driver.pub_points.publish(cloud_xyz(capture.frames_xyz()[i], int(capture.stamps_ns[i])))
            driver.pace(0.03)
        assert driver.wait(lambda: int(driver.diagnostics().get("frames_processed", "0")) >= frames
                           and "profile" in driver.diagnostics(), 20.0), \
            f"{driver.diagnostics()}\n{log_path.read_text(errors='replace')}"
        return driver.diagnostics()
    finally:
        driver.close()
        interrupt(proc, timeout_s=10.0)
        proc.communicate()


def test_profile_parameter_and_auto_choice_on_diagnostics(tmp_path):
    diag = _run(tmp_path / "named", "-p", "profile:=vehicle")
    assert diag["profile"] == "vehicle (set by the profile parameter)"
    diag = _run(tmp_path / "auto", frames=4)
    assert diag["profile"].startswith("object (auto: 95% of the points within"), diag["profile"]
