"""One fault boundary per tick (issue 16 §1): an exception injected into each stage of the
autopilot's step in turn -- estimator, commander, AUTO.MISSION, RTL, offboard, setpoint
shaping, controller, allocator, GCS streams, trace -- never leaves a HIL_SENSOR unanswered. A flight stage's failure
is PX4's failsafe (Hold; a repeat within 2 s: Land), told in a STATUSTEXT and counted in the
JSON stats; telemetry keeps flowing. On the in-process rig (tests/_ap_harness.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _ap_harness import Harness, wp
from pymavlink.dialects.v20 import common as M

import tiltsil.autopilot.runner as runner_mod


class Injected(RuntimeError):
    pass


def _flaky(fn, n):
    """``fn`` that raises :class:`Injected` on its next ``n`` calls."""
    left = [n]

    def f(*a, **k):
        if left[0] > 0:
            left[0] -= 1
            raise Injected("injected fault")
        return fn(*a, **k)

    f.left = left
    return f


def _airborne(h: Harness, mode: str) -> None:
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    if mode == "MISSION":
        assert h.upload([wp(0, 0, 0, 10, cmd=22), wp(1, 80, 0, 10), wp(2, 0, 0, 10)]) == M.MAV_MISSION_ACCEPTED
        h.step(2)
        assert h.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
        h.run_until(lambda: h.ap.gcs.missions.current_seq == 1 and h.pos[0] > 5, 60, "on leg 1")
        return
    assert h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == M.MAV_RESULT_ACCEPTED
    h.run_until(lambda: h.mode == "HOLD", 30, "take-off complete")
    if mode == "OFFBOARD":
        h.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, 30, 0, -5,
                                                               0, 0, 0, 0, 0, 0, 0, 0))
        assert h.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
        h.step(50)
    elif mode == "RTL":
        h.teleport((60.0, 0.0, -5.0))
        assert h.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
        h.step(50)
    assert h.mode == mode


def _inject(h: Harness, stage: str, n: int, monkeypatch):
    ap, cmd = h.ap, h.ap.commander
    if stage == "estimator":
        h.est.on_hil_sensor = _flaky(h.est.on_hil_sensor, n)
    elif stage == "commander":
        cmd._step = _flaky(cmd._step, n)
    elif stage == "auto_mission":
        cmd.auto.step = _flaky(cmd.auto.step, n)
    elif stage == "rtl":
        cmd.rtl.step = _flaky(cmd.rtl.step, n)
    elif stage == "offboard":
        cmd._offboard_setpoint = _flaky(cmd._offboard_setpoint, n)
    elif stage == "setpoint_shaping":
        ap._auto_shaper.apply = _flaky(ap._auto_shaper.apply, n)
    elif stage == "controller":
        ap.controller.update = _flaky(ap.controller.update, n)
    elif stage == "allocator":
        monkeypatch.setattr(runner_mod, "_controls_of", _flaky(runner_mod._controls_of, n))  # the actuator map of the allocation
    elif stage == "gcs_streams":
        ap.gcs.tick = _flaky(ap.gcs.tick, n)
    elif stage == "trace":
        ap.trace_every = 1
        monkeypatch.setattr(runner_mod, "TracePoint", _flaky(runner_mod.TracePoint, n))


CASES = [("estimator", "HOLD"), ("commander", "HOLD"), ("auto_mission", "MISSION"), ("rtl", "RTL"),
         ("offboard", "OFFBOARD"), ("setpoint_shaping", "HOLD"), ("controller", "HOLD"), ("allocator", "HOLD"), ("gcs_streams", "HOLD"),
         ("trace", "HOLD")]


@pytest.mark.parametrize("stage, mode", CASES)
def test_a_failing_stage_is_a_failsafe_and_every_step_is_answered(stage, mode, monkeypatch):
    h = Harness(COM_OF_LOSS_T=600)
    h.step(5)
    _airborne(h, mode)
    sent0, steps0 = len(h.sent), h.sensors
    _inject(h, stage, 1, monkeypatch)
    h.step(30)
    assert h.unanswered() == 0
    assert h.ap.stats.stage_failures == {stage: 1}, h.ap.stats.errors
    st = h.ap.status()
    assert st["stage_failures"] == {stage: 1} and st["unanswered_steps"] == 0
    telemetry = stage in runner_mod.TELEMETRY_STAGES
    assert h.said(f"Failsafe: {stage} error" + ("" if telemetry else ", Hold"))
    later = [m.get_type() for m in h.sent[sent0:]]
    assert later.count("LOCAL_POSITION_NED") >= 2  # telemetry keeps flowing (30 Hz of sim time)
    assert [t for t, _ in h.answers[-30:]] == [h.t - 4000 * k for k in range(29, -1, -1)]  # each step, in order
    if telemetry:
        assert h.mode == mode  # a telemetry failure is a data-link loss: no flight failsafe
        return
    assert h.mode == "HOLD" and h.ap.commander.armed
    # a second failure within 2 s of sim time: Land, then landed and disarmed
    if mode != "HOLD":  # the user takes the mode again (PX4: a failsafe Hold is left by a mode switch)
        c = {"MISSION": (M.MAV_CMD_MISSION_START, 0, 0), "RTL": (M.MAV_CMD_NAV_RETURN_TO_LAUNCH,),
             "OFFBOARD": (M.MAV_CMD_DO_SET_MODE, 1, 6, 0)}[mode]
        assert h.command(*c) == M.MAV_RESULT_ACCEPTED and h.mode == mode
    _inject(h, stage, 1, monkeypatch)
    h.step(5)
    assert h.mode == "LAND"
    h.run_until(lambda: not h.ap.commander.armed, 60, "landed")
    assert h.unanswered() == 0 and h.sensors > steps0


def test_commander_down_for_good_runner_emergency_holds_then_lands():
    h = Harness()
    h.step(5)
    _airborne(h, "HOLD")
    z0 = h.pos[2]

    def broken(*a, **k):
        raise Injected("commander broken")

    h.ap.commander._step = broken
    h.step(int(1.5e6 / 4000))
    assert abs(h.pos[2] - z0) < 0.05  # holds for 2 s (PX4's Hold first)
    h.run_until(lambda: not h.ap.commander.armed, 60, "emergency landing")
    assert h.pos[2] > -0.1 and h.unanswered() == 0
    st = h.ap.status()
    assert st["emergency_steps"] > 0 and st["stage_failures"]["commander"] > 100
    h.step(10)
    assert h.answers[-1][1] is False  # motors off once down


def test_failure_counts_and_logs_are_bounded():
    h = Harness()
    h.step(5)
    h.est.on_hil_sensor = _flaky(h.est.on_hil_sensor, 10 ** 9)
    h.step(2000)
    assert h.unanswered() == 0 and h.ap.stats.stage_failures["estimator"] == 2000
    assert len(h.ap.stats.errors) <= 100
    texts = [t for t in h.texts() if t.startswith("Failsafe")]
    assert 1 <= len(texts) <= 10  # STATUSTEXT rate-limited (one per kind per wall second)
    assert np.all(np.isfinite(h.pos))
