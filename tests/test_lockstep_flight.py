"""``tiltsil bridge`` + ``tiltsil autopilot`` (subprocesses, real sockets) in lockstep fly the mission
"take off to 5 m, hold 60 s of sim time, land" through MAVSDK (``missions.mavsdk_link`` driving
the mission layer's ``MissionExecutor``), and the trajectory is compared with the in-process flight of
the same mission (``missions.runner.fly``).

Pass criteria:

* zero missed steps: bridge lockstep timeouts = 0 and every HIL_SENSOR answered exactly once
  (autopilot: ``unanswered_steps == 0``, no repeated sensor time);
* the same trajectory, phase by phase. The MAVSDK path cannot start the phases at the same sim
  time as the in-process flight (the take-off setpoint arrives when the ground-station process
  gets to send it, the land ramp begins when it has *seen* 60 s of hold in telemetry), so each
  phase is aligned on the sim time at which the autopilot received its first setpoint, and
  positions are compared at equal time since that instant. Tolerance ``POS_TOL_M`` (below).

Why ``POS_TOL_M = 0.10 m``: the MAVLink path quantises what the controller sees (HIL_STATE_QUATERNION
position degE7 ~ 1.1 cm north / 0.75 cm east, altitude 1 mm, velocity 1 cm/s) and what it is told
(the executor's land ramp, 0.5 m/s, reaches the autopilot as a staircase sampled at the 30 Hz
LOCAL_POSITION_NED telemetry rate, i.e. <= 1.7 cm steps, with a sim-time latency that varies by a
few telemetry periods, 0.5 m/s x ~0.1 s ~ 5 cm). The take-off is a 5 m step in both flights, where
1 cm/s velocity quantisation through the velocity loop (Kp = 1 /s) shifts the response by well under
1 cm. 10 cm bounds the sum with margin, and is 2 % of the 5 m manoeuvre; any real difference in the
control path (a sign, a frame, a unit, a skipped step) is far larger.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import mavsdk  # noqa: F401  (a hard dependency: a missing one fails here, never skips)

from tiltsil.missions.mavsdk_link import MavsdkLink, fly_mission
from tiltsil.missions.runner import fly
from tiltsil.missions.schema import load_mission

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_mavsdk_flight import SPEED, VEHICLE, Stack  # noqa: E402

POS_TOL_M = 0.10
HOLD_S = 60.0

MISSION = f"""
name = "lockstep_tko5_hold60_land"
description = "take off to 5 m, hold 60 s, land"
vehicle = "{VEHICLE.as_posix()}"
seed = 3
duration_limit_s = 150

[[steps]]
kind = "takeoff"
altitude_m = 5.0
tolerance_m = 0.3

[[steps]]
kind = "hold"
seconds = {HOLD_S}

[[steps]]
kind = "land"
descent_speed_m_s = 0.5
"""


def _phase_times_inprocess(events):
    t_tko = next(e.time_us for e in events if e.kind == "takeoff" and e.event == "start")
    t_land = next(e.time_us for e in events if e.kind == "land" and e.event == "start")
    return t_tko, t_land


def _phase_times_autopilot(changes):
    """First setpoint of the take-off (z about -5) and of the land ramp (first later change)."""
    t_tko = next(c["time_us"] for c in changes if c["position_ned"][2] < -4.0)
    t_land = next(c["time_us"] for c in changes if c["time_us"] > t_tko and c["position_ned"][2] > -4.999)
    return t_tko, t_land


def _interp(t_src, x_src, t_query):
    return np.stack([np.interp(t_query, t_src, x_src[:, k]) for k in range(x_src.shape[1])], axis=1)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lockstep")
    mpath = tmp / "mission.toml"
    mpath.write_text(MISSION)
    import dataclasses

    # MAVSDK drives the autopilot with offboard setpoints (PX4: no shaping), so the in-process
    # reference flies the mission's targets unshaped too (setpoints = "offboard")
    mission = dataclasses.replace(load_mission(mpath), setpoints="offboard")
    ref = fly(mission, out_dir=None, plots=False, record=False)

    trace = tmp / "trace.jsonl"
    stack = Stack(speed_factor=SPEED, extra_ap_args=("--trace", str(trace)), log_dir=tmp)

    async def run():
        link = MavsdkLink(stack.url)
        await link.connect(timeout_s=30)
        try:
            return await fly_mission(link, mission.steps, sim_timeout_s=200)
        finally:
            await link.close()

    import asyncio

    try:
        flight = asyncio.run(run())
    finally:
        ap_status, br_status = stack.stop()
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    return mission, ref, flight, ap_status, br_status, rows, tmp


def test_lockstep_no_missed_steps(flights):
    mission, ref, flight, ap, br, rows, tmp = flights
    assert flight.done and not flight.failures, (flight.failures, ap["events"])
    assert br["timeouts"] == 0, (tmp / "bridge.stderr").read_text()[-2000:]
    assert ap["unanswered_steps"] == 0
    assert ap["non_monotonic_sensor_times"] == 0  # no HIL_SENSOR re-sent, none answered twice
    assert ap["sensor_steps"] >= (HOLD_S + 10) * 250
    assert ap["offboard_losses"] == 0
    print(f"\nlockstep: {ap['sensor_steps']} steps, {br['timeouts']} timeouts, max step {ap['max_step_wall_ms']} ms wall, "
          f"sim {ap['sim_time_s']} s")


def test_lockstep_trajectory_matches_inprocess_flight(flights):
    mission, ref, flight, ap, br, rows, tmp = flights
    t_ap = np.array([r["time_us"] for r in rows], dtype=float)
    p_ap = np.array([r["position_ned"] for r in rows])
    d = ref.data
    t_ip = d["t"] * 1e6
    p_ip = d["pos"]
    tko_ip, land_ip = _phase_times_inprocess(ref.events)
    tko_ap, land_ap = _phase_times_autopilot(ap["offboard_position_setpoint_changes"])
    # take-off and hold: until the land ramp starts in either flight
    span = min(land_ip - tko_ip, land_ap - tko_ap)
    tau = np.arange(0, span, 20_000.0)
    e_tko = np.linalg.norm(_interp(t_ap, p_ap, tko_ap + tau) - _interp(t_ip, p_ip, tko_ip + tau), axis=1)
    # landing: from the ramp start until both are down (descent 5 m at 0.5 m/s = 10 s) + 2 s
    tau_l = np.arange(0, 12e6, 20_000.0)
    tau_l = tau_l[(land_ap + tau_l <= t_ap[-1]) & (land_ip + tau_l <= t_ip[-1])]
    e_land = np.linalg.norm(_interp(t_ap, p_ap, land_ap + tau_l) - _interp(t_ip, p_ip, land_ip + tau_l), axis=1)
    print(f"\ntrajectory difference: take-off+hold max {e_tko.max() * 100:.2f} cm (rms {np.sqrt(np.mean(e_tko ** 2)) * 100:.2f} cm), "
          f"landing max {e_land.max() * 100:.2f} cm; hold lasted {(land_ap - tko_ap) / 1e6:.3f} s vs {(land_ip - tko_ip) / 1e6:.3f} s "
          f"(from the take-off setpoint)")
    assert len(tau) > 60 * 50 and len(tau_l) > 10 * 50
    assert e_tko.max() < POS_TOL_M
    assert e_land.max() < POS_TOL_M
    # and both reached and held 5 m
    hold = (t_ap > tko_ap + 20e6) & (t_ap < land_ap)
    assert np.all(np.abs(p_ap[hold, 2] + 5.0) < 0.05)
    # landed and disarmed at the end
    assert rows[-1]["position_ned"][2] > -0.05 and not rows[-1]["armed"]
