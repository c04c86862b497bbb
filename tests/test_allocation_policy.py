"""The allocation policies (``[controller] allocation``): ``prioritized`` (default) and ``clip``
(pseudo-inverse, then per-rotor clipping, as simple firmware does).

Truth: closed forms (the pseudo-inverse, the per-rotor projection onto |F| <= F_max and the tilt
range), the prioritized allocator itself where nothing needs clipping, and the measured outcome
of the paper's Fig. 10 mission with each policy (pinned: docs/flying.md, "Allocation policies").
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from tiltsil.allocator.minmax import OUT_N, allocate_into
from tiltsil.allocator.runtime import (POLICIES, POLICY_CLIP, POLICY_PRIORITIZED, Allocator, ClipAllocator,
                                       allocate_policy_into, allocator_for, clip_allocation)
from tiltsil.config import load_vehicle, vehicle_from_dict
from tiltsil.errors import ConfigError
from tiltsil.frames import weight_in_body

ROOT = Path(__file__).resolve().parents[1]


def _with(cfg, policy):
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, allocation=policy))


def test_config_key_default_and_validation(tmp_path):
    cfg = load_vehicle("paper_pil")
    assert cfg.controller.allocation == "prioritized" and POLICIES == ("prioritized", "clip", "desaturate")
    import tomllib

    data = tomllib.loads((ROOT / "configs" / "paper_pil.toml").read_text())
    data.setdefault("controller", {})["allocation"] = "clip"
    assert vehicle_from_dict(data, "x.toml").controller.allocation == "clip"
    data["controller"]["allocation"] = "greedy"
    with pytest.raises(ConfigError, match=r"x\.toml: controller\.allocation = 'greedy': expected one of prioritized, clip"):
        vehicle_from_dict(data, "x.toml")
    data["controller"]["allocation"] = 3
    with pytest.raises(ConfigError, match="controller.allocation = 3: expected a string"):
        vehicle_from_dict(data, "x.toml")


def test_selection_point_and_the_controller_use_the_policy():
    from tiltsil.autopilot.controller import FullPoseController

    cfg = load_vehicle("paper_pil")
    assert type(allocator_for(cfg)) is Allocator and type(allocator_for(_with(cfg, "clip"))) is ClipAllocator
    assert FullPoseController(_with(cfg, "clip")).allocator.policy == "clip"
    assert FullPoseController(cfg).allocator.policy == "prioritized"
    al = Allocator(cfg)
    rng = np.random.default_rng(3)
    for _ in range(50):
        w = rng.normal(0.0, [8, 8, 25, 1.5, 1.5, 1.0])
        a, b = np.empty(OUT_N), np.empty(OUT_N)
        ra = allocate_policy_into(POLICY_PRIORITIZED, a, w, np.zeros(6), False, *al._args, al._kf)
        rb = allocate_into(b, w, np.zeros(6), False, *al._args, al._kf)
        assert ra == rb and np.array_equal(a, b)
        c = np.empty(OUT_N)
        allocate_policy_into(POLICY_CLIP, c, w, np.zeros(6), False, *al._args, al._kf)
        f, _, _ = clip_allocation(w, al.model.M_pinv, al.model.max_thrust_n, al.model.tilt_cone)
        assert np.array_equal(c[0:8], f)


@pytest.mark.parametrize("name", ["paper_pil", "inhouse_hw"])
def test_clip_is_the_pseudo_inverse_clipped_per_rotor(name):
    cfg = load_vehicle(name)
    clip = ClipAllocator(cfg)
    pri = Allocator(cfg)
    m = clip.model
    fmax = m.max_thrust_n
    amax = math.pi if math.isnan(m.tilt_cone) else math.atan(m.tilt_cone)
    rng = np.random.default_rng(7)
    n_clipped = 0
    for k in range(400):
        roll, pitch = rng.uniform(-1.4, 1.4, 2)
        w = np.concatenate([-weight_in_body(roll, pitch, cfg.airframe.mass_kg, cfg.environment.gravity_m_s2),
                            rng.normal(0.0, 0.6, 3)]) * rng.uniform(0.5, 2.5)
        a = clip.allocate(w, keep=np.zeros(6))
        f0 = m.M_pinv @ w
        for i in range(4):
            fh, fv = f0[2 * i], f0[2 * i + 1]
            t = min(math.hypot(fh, fv), fmax)  # closed form: clip |F| to F_max and alpha to the range
            al = min(amax, max(-amax, math.atan2(fh, fv)))
            assert a.f[2 * i] == pytest.approx(t * math.sin(al), abs=1e-9)
            assert a.f[2 * i + 1] == pytest.approx(t * math.cos(al), abs=1e-9)
            assert a.thrust_n[i] <= fmax * (1 + 1e-9) and abs(a.tilt_rad[i]) <= amax + 1e-9
        np.testing.assert_allclose(a.achieved_wrench, m.M @ a.f, atol=1e-9)
        if a.mode == "clipped":
            n_clipped += 1
            assert a.saturated and a.demand_ratio * fmax >= np.max(np.hypot(f0[0::2], f0[1::2])) - 1e-9
        else:  # nothing to clip: the prioritized allocator's minimum-norm answer, bit for bit
            b = pri.allocate(w)
            assert b.mode == "min_norm" and np.array_equal(a.f, b.f)
            np.testing.assert_allclose(a.achieved_wrench, w, atol=1e-9)
    assert 50 < n_clipped < 400  # both branches exercised


def test_clip_distorts_a_wrench_prioritized_produces_exactly():
    """Hovering at 66/66 deg with a moment: the pseudo-inverse asks more than F_max of a rotor;
    prioritized moves in the null space and produces the wrench exactly (demand < 1), clip
    clips that rotor and misses the wrench (force and moment, here by ~0.01 N m of yaw)."""
    cfg = load_vehicle("paper_pil")
    w = np.concatenate([-weight_in_body(math.radians(66), math.radians(66), cfg.airframe.mass_kg,
                                        cfg.environment.gravity_m_s2), [0.8, -0.8, 0.0]])
    p = Allocator(cfg).allocate(w)
    c = ClipAllocator(cfg).allocate(w)
    assert p.mode == "redistributed" and p.demand_ratio < 1.0
    np.testing.assert_allclose(p.achieved_wrench, w, atol=1e-9)
    assert c.mode == "clipped" and c.demand_ratio > 1.0
    assert float(np.max(np.abs(c.achieved_wrench - w))) > 1e-3  # not produced


# --------------------------------------------------------------------------- flights (pinned)
def _fly(mission, policy):
    from tiltsil.missions.runner import fly

    m = dataclasses.replace(mission, vehicle=_with(mission.vehicle, policy))
    return fly(m, None, plots=False, record=False).summary.to_dict()


@pytest.fixture(scope="module")
def beta63():
    from tiltsil.missions.schema import load_mission

    mission = load_mission("pil_beta63")
    return {p: _fly(mission, p) for p in POLICIES}


def test_pil_beta63_prioritized_tracks_clip_and_desaturate_lose_attitude(beta63):
    """Measured (docs/flying.md, campaigns/paper/fig7_10.toml): with PX4's setpoint shaping and
    world-frame force limit the 14 m move at 63 deg drives the two loaded rotors to F_max.
    prioritized keeps gravity compensation and the moment and tracks; clip (PX4 CA_METHOD 0)
    clips those rotors, the moment goes with them and the attitude is lost (Fig. 10's outcome);
    desaturate (PX4's sequential desaturation) gives up roll/pitch after the thrust cut and
    leaves the 5 deg bound too."""
    p, c, d = beta63["prioritized"], beta63["clip"], beta63["desaturate"]
    assert p["verdict"] == "tracked" and p["max_attitude_error_deg"] < 2.0
    assert p["max_demand_ratio"] > 1.0 and p["saturated_s"] > 0.5  # the rotors reached F_max
    for s in (c, d):
        assert s["verdict"] == "not_tracked" and s["max_attitude_error_deg"] > 5.0
        assert s["saturated_s"] > 0.0


def test_beyond_63_deg_clip_loses_attitude_prioritized_does_not(tmp_path):
    """Measured (docs/flying.md): the same mission at 66 deg saturates; clip then loses attitude
    (error above the 5 deg verdict bound), prioritized tracks it (error ~1 deg)."""
    from tiltsil.missions.schema import load_mission

    src = (ROOT / "missions" / "paper" / "pil_beta63.toml").read_text()
    f = tmp_path / "pil_beta66.toml"
    f.write_text(src.replace("beta_deg = 63", "beta_deg = 66").replace('name = "pil_beta63"', 'name = "pil_beta66"'))
    mission = load_mission(f)
    p, c = _fly(mission, "prioritized"), _fly(mission, "clip")
    assert p["verdict"] == "tracked" and p["max_attitude_error_deg"] < 2.0
    assert c["verdict"] == "not_tracked" and c["max_attitude_error_deg"] > 5.0
    assert c["max_demand_ratio"] > 1.0 and c["saturated_s"] > 0.0


# --------------------------------------------------------------------------- over MAVLink
def settled_attitude_error_deg(flight, mission) -> float:
    """Largest angle [deg] between the attitude and roll = pitch = beta once the eq. (57) ramp
    has settled (ramp trigger at ``trigger_z_m``, + ``duration_s``, + the attitude loop's
    settling time, as the in-process verdict counts it) until the end of the flight."""
    from tiltsil.frames import euler_to_quat, quat_angle
    from tiltsil.missions.runner import effective_settle_s

    ramp = mission.steps[0]
    beta = math.radians(ramp.beta_deg)
    ref = euler_to_quat(beta, beta, 0.0)
    s = [x for x in flight.samples if x.armed]
    t_trig = next(x.time_us for x in s if x.position_ned[2] <= ramp.trigger_z_m)
    t0 = t_trig + (ramp.duration_s + effective_settle_s(mission)) * 1e6
    return max(math.degrees(float(quat_angle(np.asarray(x.quat), ref))) for x in s if x.time_us >= t0)


@pytest.mark.parametrize("policy", ["clip"])
async def test_pil_beta63_over_mavlink_with_the_autopilot_policy(policy, tmp_path):
    """pil_beta63 flown through MAVSDK against ``tiltsil autopilot --param TS_ALLOC=1`` (clip):
    the same outcome as in process -- the attitude is lost once the move saturates the loaded
    rotors (docs/flying.md). Over MAVLink the mission is flown in OFFBOARD (PX4: no setpoint
    shaping), so the move's demand is larger than in process, not smaller."""
    import importlib.util

    from tiltsil.missions.mavsdk_link import MavsdkLink, fly_mission
    from tiltsil.missions.schema import load_mission

    spec = importlib.util.spec_from_file_location("_tmp_mission_tests", ROOT / "tests" / "test_mission_protocol.py")
    mp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mp)
    mission = load_mission("pil_beta63")
    stack = mp._Stack(tmp_path, extra_ap_args=("--param", "COM_OF_LOSS_T=30", "--param", f"TS_ALLOC={POLICIES.index(policy)}"))
    try:
        link = MavsdkLink(stack.url)
        await link.connect(timeout_s=30)
        try:
            flight = await fly_mission(link, mission.steps, sim_timeout_s=120)
        finally:
            await link.close()
    finally:
        ap, br = stack.stop()
    assert flight.done and not flight.failures, flight.failures
    assert br.get("timeouts") == 0 and ap.get("offboard_losses") == 0
    err = settled_attitude_error_deg(flight, mission)
    assert err > 5.0, err
