"""The compiled flight loop (missions.fast_loop) against the per-tick Python path, the
controller's plain-Python path against its compiled step, memory and divergence."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from tiltsil.allocator.runtime import POLICIES, allocator_for
from tiltsil.autopilot.controller import FullPoseController, PoseSetpoint
from tiltsil.frames import euler_to_quat
from tiltsil.missions.runner import fly
from tiltsil.missions.schema import load_mission
from tiltsil.vehicle_model.simulator import Simulator

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper"
PIL = ROOT / "configs" / "paper_pil.toml"


def _messages(path) -> list:
    with open(path, "rb") as f:  # /summary carries the wall time, the only non-sim number
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False) if c.topic != "/summary"]


def _same_flight(a, b) -> None:
    A, B = a.data.array, b.data.array
    assert A.shape == B.shape
    assert np.array_equal(A, B, equal_nan=True)  # bit for bit, every column of every tick
    assert [e.as_dict() for e in a.events] == [e.as_dict() for e in b.events]
    sa, sb = a.summary.to_dict(), b.summary.to_dict()
    for k in ("wall_time_s", "realtime_factor"):
        sa.pop(k), sb.pop(k)
    assert json.dumps(sa, sort_keys=True) == json.dumps(sb, sort_keys=True)


@pytest.mark.parametrize("path", sorted(PAPER.glob("*.toml")), ids=lambda p: p.stem)
def test_paper_flights_bit_identical_to_per_tick_path(path, tmp_path):
    m = load_mission(path)
    slow = fly(m, tmp_path / "slow", plots=False, fast=False)
    quick = fly(m, tmp_path / "fast", plots=False, fast=True)
    _same_flight(slow, quick)
    assert _messages(slow.mcap_path) == _messages(quick.mcap_path)  # the log too, message by message


@pytest.mark.parametrize("setpoints", ["auto", "offboard"])
def test_gusts_goto_at_speed_and_land_bit_identical(tmp_path, setpoints):
    """Turbulent wind (drawn ahead of the physics and rewound on an early return), a goto at a
    set speed (auto: the leg's cruise speed of PX4's shaped trajectory; offboard: a setpoint
    that moves every tick), an attitude step, a landing with touchdown."""
    p = tmp_path / "m.toml"
    p.write_text(f'''vehicle = "{PIL}"
name = "mixed"
setpoints = "{setpoints}"
seed = 5
duration_limit_s = 40
[wind]
velocity_ned_m_s = [0.5, -0.3, 0.0]
gust_std_m_s = 0.4
seed = 2
[rates]
record_hz = 25
[[steps]]
kind = "takeoff"
altitude_m = 3.0
[[steps]]
kind = "goto"
position_ned_m = [2.0, 1.0, -3.0]
speed_m_s = 1.0
tolerance_m = 0.3
timeout_s = 12
[[steps]]
kind = "attitude_step"
roll_deg = 15
pitch_deg = -10
[[steps]]
kind = "hold"
seconds = 2.0
[[steps]]
kind = "land"
descent_speed_m_s = 1.0
''')
    m = load_mission(p)
    slow = fly(m, tmp_path / "slow", plots=False, fast=False)
    quick = fly(m, tmp_path / "fast", plots=False, fast=True)
    kinds = [(e.kind, e.event) for e in slow.events]
    assert ("goto", "done") in kinds and ("land", "done") in kinds  # the path under test was flown
    _same_flight(slow, quick)
    assert _messages(slow.mcap_path) == _messages(quick.mcap_path)


def test_clip_policy_flight_beyond_the_envelope_bit_identical(tmp_path):
    """pil_beta63 at 66 deg with the clip policy: rotors clipped for seconds (the policy's
    compiled selection inside the fast loop) -- the same flight as the per-tick path."""
    src = (PAPER / "pil_beta63.toml").read_text().replace("beta_deg = 63", "beta_deg = 66").replace('name = "pil_beta63"', 'name = "b66"')
    f = tmp_path / "b66.toml"
    f.write_text(src.replace('vehicle = "paper_pil"', f'vehicle = "{PIL}"'))
    m = load_mission(f)
    m = dataclasses.replace(m, vehicle=dataclasses.replace(m.vehicle, controller=dataclasses.replace(m.vehicle.controller, allocation="clip")))
    slow = fly(m, None, plots=False, record=False, fast=False)
    quick = fly(m, None, plots=False, record=False, fast=True)
    assert quick.summary.saturated_s > 0.0  # clipping happened
    _same_flight(slow, quick)


class _PlainAllocator:
    """The runtime allocator behind a wrapper: the controller then runs its plain-Python path
    (_control_law, Allocator.allocate, _post_update one by one) instead of the compiled step."""

    def __init__(self, cfg):
        self.inner = allocator_for(cfg)

    def allocate(self, wrench_frd, keep=None):
        return self.inner.allocate(wrench_frd, keep=keep)


@pytest.mark.parametrize("policy", POLICIES)
def test_controller_plain_python_path_equals_compiled_step(pil, policy):
    """Two identical closed loops, one per controller path, flown 6 s through a take-off, an
    attitude step and a move: every output of every step equal bit for bit (each allocation
    policy: the compiled step selects it by code, the plain path calls the allocator object)."""
    cfg = dataclasses.replace(pil, controller=dataclasses.replace(pil.controller, allocation=policy))
    sims = [Simulator(cfg, rng=np.random.default_rng(0)) for _ in range(2)]
    ctrls = [FullPoseController(cfg), FullPoseController(cfg, allocator=_PlainAllocator(cfg))]
    assert ctrls[0].compiled and not ctrls[1].compiled
    for k in range(1500):
        t = k * 4000
        q = euler_to_quat(0.0, 0.0, 0.0) if t < 2_000_000 else euler_to_quat(0.4, -0.3, 0.2)
        sp = PoseSetpoint(np.array([0.0, 0.0, -2.0] if t < 3_000_000 else [1.0, -1.0, -2.5]), q)
        outs = []
        for sim, c in zip(sims, ctrls):
            o = c.update(t, sim.state, sp)
            sim.command(o.motor_speed_rad_s, o.tilt_rad)
            sim.advance(4000)
            outs.append(o)
        a, b = outs
        for f in ("wrench_frd", "motor_speed_rad_s", "tilt_rad", "rate_setpoint_frd", "velocity_setpoint_ned", "accel_command_ned",
                  "force_disturbance_ned", "moment_disturbance_frd"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (k, f)
        assert a.attitude_error_rad == b.attitude_error_rad
        assert a.allocation.mode == b.allocation.mode and np.array_equal(a.allocation.achieved_wrench, b.allocation.achieved_wrench)
    assert not sims[0].state.on_ground  # it flew


def _short(tmp_path, limit: str, extra: str = "") -> Path:
    p = tmp_path / "short.toml"
    p.write_text(f'vehicle = "{PIL}"\nname = "short"\nduration_limit_s = {limit}\n{extra}\n'
                 '[[steps]]\nkind = "takeoff"\naltitude_m = 2.0\n[[steps]]\nkind = "hold"\nseconds = 3.0\n')
    return p


@pytest.mark.parametrize("limit", ["86400", "36000"])  # 1e12 is refused by the schema now (at most a day)
def test_buffers_follow_the_flight_not_the_limit(tmp_path, limit):
    res = fly(load_mission(_short(tmp_path, limit)), None, plots=False, record=False)
    assert res.summary.steps_completed == 2
    assert res.summary.flight_time_s < 30
    # rows for the flight (a few seconds at 250 Hz; the first 60 s are allocated up front), not
    # for the limit (36000 s would be 4.5 GB)
    assert res.data.raw.nbytes < 16e6
    assert res.data.n == pytest.approx(res.summary.flight_time_s * 250, abs=2)


def test_diverging_physics_ends_as_verdict_with_a_finished_log(tmp_path):
    import dataclasses

    m = load_mission(_short(tmp_path, "30"))  # a 1e6 m/s wind: a file may not say it (at most 50 m/s), a program can
    m = dataclasses.replace(m, wind=dataclasses.replace(m.wind, velocity_ned_m_s=(1e6, 0.0, 0.0)))
    res = fly(m, tmp_path / "out", plots=False)
    s = res.summary
    assert s.verdict == "diverged"
    assert "diverged" in s.verdict_reasons[0] and "at t = " in s.verdict_reasons[0]
    assert s.flight_time_s < 1.0  # stopped when it diverged, not at the limit
    with open(res.mcap_path, "rb") as f:  # a finished, readable MCAP with the status and summary
        msgs = {c.topic: json.loads(msg.data) for _, c, msg in make_reader(f).iter_messages()}
    assert msgs["/mission/status"]["status"] == "diverged"
    assert msgs["/summary"]["verdict"] == "diverged"
    slow = fly(m, None, plots=False, record=False, fast=False)  # the per-tick path agrees
    assert slow.summary.verdict == "diverged" and slow.summary.verdict_reasons == s.verdict_reasons


def test_compiled_stretch_and_log_kernels_release_the_gil():
    """The envelope-margin and recording workers run beside a compiled stretch only if the
    stretch (and the log's batch kernels, and the margin solver) do not hold the GIL."""
    from tiltsil.allocator.minmax import solve_max_seq_serial
    from tiltsil.logs.flight_messages import stretch_values
    from tiltsil.logs.json_templates import assemble
    from tiltsil.missions.fast_loop import run_ticks

    for k in (run_ticks, stretch_values, assemble, solve_max_seq_serial):
        assert k.targetoptions.get("nogil") is True, k.__name__
