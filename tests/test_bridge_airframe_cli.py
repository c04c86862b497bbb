"""PX4 airframe files vs the one rotor model, and the ``tiltsil bridge`` command line."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltsil.bridge.airframe import (
    airframe_filename,
    geometry_params,
    hitl_airframe,
    parse_airframe,
    sitl_airframe,
)
from tiltsil.bridge.cli import parse_link
from px4_peer import Px4TestPeer
from tiltsil.config import load_vehicle
from tiltsil.errors import TiltsilError
from tiltsil.vehicle_model.rotor_geometry import geometry_from_config, rotor_wrenches, thrust_directions
from _procs import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG_FILES = sorted((ROOT / "configs").glob("*.toml"))


def _px4_tilted_axis(tilt_angle_rad: float, tilt_direction_rad: float) -> np.ndarray:
    """PX4 ActuatorEffectivenessRotors::tiltedAxis: Dcm(Euler(0, -tilt, dir)) * (0, 0, -1)."""
    th, psi = -tilt_angle_rad, tilt_direction_rad
    ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
    rz = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    return rz @ ry @ np.array([0.0, 0.0, -1.0])


@pytest.mark.parametrize("path", CONFIG_FILES, ids=lambda p: p.stem)
def test_generated_params_match_rotor_geometry(path):
    cfg = load_vehicle(path)
    g = geometry_from_config(cfg)
    p = parse_airframe(sitl_airframe(cfg))
    assert p["CA_AIRFRAME"] == 8  # Multirotor with Tilt
    assert p["CA_ROTOR_COUNT"] == 4 and p["CA_SV_TL_COUNT"] == 4
    assert p["THR_MDL_FAC"] == 1
    rng = math.radians(min(cfg.tilt.range_deg, 90.0))
    for i in range(4):
        np.testing.assert_allclose([p[f"CA_ROTOR{i}_P{a}"] for a in "XYZ"], g.position[i], atol=1e-9)
        # PX4: KM > 0 = CCW; tiltsil spin = +1 = CCW; magnitude k_m/k_f
        assert p[f"CA_ROTOR{i}_KM"] == pytest.approx(g.spin[i] * cfg.rotor.km_over_kf_m)
        assert p[f"CA_ROTOR{i}_TILT"] == i + 1
        assert p[f"CA_SV_TL{i}_MINA"] == -p[f"CA_SV_TL{i}_MAXA"]  # symmetric: zero trim = upright
        # PX4's tilted rotor axis at the max tilt = tiltsil's thrust direction at +range
        td = math.radians(p[f"CA_SV_TL{i}_TD"])
        px4_axis = _px4_tilted_axis(math.radians(p[f"CA_SV_TL{i}_MAXA"]), td)
        alphas = np.zeros(4)
        alphas[i] = rng
        np.testing.assert_allclose(px4_axis, thrust_directions(g, alphas)[i], atol=1e-9)
        # PX4 updateTorqueSign: rotate position by -TD, y < 0 -> +1 yaw torque for +servo
        c, s = math.cos(-td), math.sin(-td)
        y_rot = s * g.position[i][0] + c * g.position[i][1]
        px4_sign = 1.0 if y_rot < -0.01 else -1.0
        thrust = np.zeros(4)
        thrust[i] = 1.0
        alphas[i] = 1e-3
        _, m = rotor_wrenches(g, thrust, alphas)
        _, m0 = rotor_wrenches(g, thrust, np.zeros(4))
        assert np.sign(m[i][2] - m0[i][2]) == px4_sign
    assert p["MPC_THR_HOVER"] == pytest.approx(cfg.weight_n / (4 * cfg.max_thrust_n), abs=1e-3)
    outs = {k: v for k, v in p.items() if k.startswith("PWM_MAIN_FUNC")}
    assert outs == {f"PWM_MAIN_FUNC{i}": 100 + i for i in range(1, 5)} | {f"PWM_MAIN_FUNC{i}": 196 + i for i in range(5, 9)}
    h = parse_airframe(hitl_airframe(cfg))
    assert h["SYS_HITL"] == 1 and h["UAVCAN_ENABLE"] == 0
    assert {k: v for k, v in h.items() if k.startswith("HIL_ACT_FUNC")} == {
        f"HIL_ACT_FUNC{i}": (100 + i if i <= 4 else 196 + i) for i in range(1, 9)
    }
    assert {k: v for k, v in h.items() if k in geometry_params(cfg)} == {k: v for k, v in p.items() if k in geometry_params(cfg)}
    assert all(h[f"HIL_ACT_DIS{i}"] == 500 for i in range(5, 9))  # servo disarmed value = centre
    for k in ("CBRK_SUPPLY_CHK", "CBRK_IO_SAFETY", "CBRK_USB_CHK"):
        assert k in h


@pytest.mark.parametrize("path", CONFIG_FILES, ids=lambda p: p.stem)
def test_shipped_airframes_are_up_to_date(path):
    cfg = load_vehicle(path)
    for kind, text in (("sitl", sitl_airframe(cfg)), ("hitl", hitl_airframe(cfg))):
        shipped = ROOT / "bridge" / "airframes" / airframe_filename(cfg, kind)
        assert shipped.read_text() == text, "regenerate: python -m tiltsil.bridge.airframe --write bridge/airframes configs/*.toml"
    assert airframe_filename(cfg, "sitl").split("_", 1)[1] == f"tiltsil_{cfg.name}"  # PX4_SIM_MODEL


def test_parse_link():
    assert parse_link(None, 0) == ("tcp", {"host": "127.0.0.1", "port": 4560})
    assert parse_link(None, 3) == ("tcp", {"host": "127.0.0.1", "port": 4563})
    assert parse_link("tcp://0.0.0.0:4561", 0) == ("tcp", {"host": "0.0.0.0", "port": 4561})
    assert parse_link("serial:///dev/ttyACM0:921600", 0) == ("serial", {"device": "/dev/ttyACM0", "baud": 921600})
    assert parse_link("serial:///dev/ttyUSB1", 0) == ("serial", {"device": "/dev/ttyUSB1", "baud": 921600})
    for bad in ("udp://1.2.3.4:5", "serial://", "tcp://h:notaport"):
        with pytest.raises(TiltsilError):
            parse_link(bad, 0)
    with pytest.raises(TiltsilError):
        parse_link("tcp://127.0.0.1:4560", 1)


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "tiltsil", "bridge", *args], cwd=ROOT, capture_output=True, text=True, timeout=120, **kw)


def test_cli_help_and_print_airframe():
    r = _cli("--help")
    assert r.returncode == 0 and "--speed-factor" in r.stdout and "serial://" in r.stdout
    cfg = load_vehicle(ROOT / "configs" / "inhouse_hw.toml")
    r = _cli("--config", "configs/inhouse_hw.toml", "--print-airframe", "sitl")
    assert r.returncode == 0 and r.stdout == sitl_airframe(cfg)
    r = _cli("--config", "configs/nope.toml")
    assert r.returncode == 2 and "no such vehicle config" in r.stderr




def test_cli_serves_one_peer_and_prints_json():
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "bridge", "--config", "configs/paper_pil.toml",
         "--link", f"tcp://127.0.0.1:{port}", "--speed-factor", "0", "--max-peers", "1", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        peer = Px4TestPeer(port=port)
        peer.connect(timeout=60)
        peer.run(100, timeout=60)
        peer.close()
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    st = json.loads(out)
    assert st["peers"] == 1 and st["steps"] == 101 and st["timeouts"] == 0 and st["faults"] == {}
    assert st["sim_time_us"] == 101 * 4000 and st["vehicle"] == "paper_pil"
    assert "lockstep engaged" in err


def test_cli_sigterm_clean_shutdown():
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "bridge", "--config", "configs/paper_pil.toml",
         "--link", f"tcp://127.0.0.1:{port}", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        peer = Px4TestPeer(port=port)
        peer.connect(timeout=60)  # listening -> signal handlers are installed
        peer.run(5, timeout=30)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        peer.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    st = json.loads(out)
    assert st["peers"] == 1 and st["sessions"][0]["ended"] == "bridge stopping"
