"""``bridge.px4_sitl`` set-up without running PX4: build resolution, the private copy (the
user's build is never written), the airframe install (shipped file vs generated for a user
config, unique autostart id), and the actuator mapping of ``tiltsil mission run`` against
its closed forms."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from tiltsil.bridge.airframe import parse_airframe, sitl_airframe
from tiltsil.bridge.px4_sitl import Endpoints, Px4Sitl, install_airframe, resolve_build
from tiltsil.config import load_vehicle
from tiltsil.errors import TiltsilError


def _fake_build(root: Path) -> Path:
    (root / "bin").mkdir(parents=True)
    (root / "bin" / "px4").write_text("#!/bin/sh\n")
    (root / "bin" / "px4-commander").write_text("px4")  # a link flattened to a file
    (root / "bin" / "px4-alias.sh").write_text("#!/bin/sh\n")
    a = root / "etc" / "init.d-posix" / "airframes"
    a.mkdir(parents=True)
    (root / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    (a / "10016_none_iris").write_text("# iris\n")
    (a / "22190_someone_else").write_text("# takes the first user id\n")
    return root


def test_resolve_build_forms_and_errors(tmp_path, monkeypatch):
    b = _fake_build(tmp_path / "checkout" / "build" / "px4_sitl_default")
    assert resolve_build(b).root == b.resolve()
    assert resolve_build(tmp_path / "checkout").root == b.resolve()  # a checkout root
    monkeypatch.setenv("TILTSIL_PX4", str(b))
    assert resolve_build(None).root == b.resolve()
    with pytest.raises(TiltsilError, match="not a PX4 SITL build"):
        resolve_build(tmp_path)
    monkeypatch.delenv("TILTSIL_PX4")
    with pytest.raises(TiltsilError, match="TILTSIL_PX4"):
        resolve_build(None)


def test_private_copy_leaves_the_build_untouched(tmp_path):
    b = _fake_build(tmp_path / "build")
    before = sorted((str(p), p.stat().st_mtime_ns) for p in b.rglob("*"))
    for p in b.rglob("*"):
        p.chmod(0o555 if p.is_dir() else 0o444)  # a read-only build (as ../shared is)
    try:
        s = Px4Sitl(resolve_build(b), load_vehicle("paper_pil"), instance=3, out_dir=tmp_path / "out")
        rootfs = s.prepare()
        px4 = s.tmp / "px4"
        assert (rootfs / "etc").resolve() == (px4 / "etc").resolve()
        assert os.readlink(px4 / "bin" / "px4-commander") == "px4"
        assert s.airframe.parent == px4 / "etc" / "init.d-posix" / "airframes"
        assert s.airframe.name == "22100_tiltsil_paper_pil" and s.autostart == 22100  # the shipped file
    finally:
        for p in b.rglob("*"):
            p.chmod(0o755 if p.is_dir() else 0o644)
    assert sorted((str(p), p.stat().st_mtime_ns) for p in b.rglob("*")) == before
    assert not any("tiltsil" in p.name for p in b.rglob("*"))
    st = s.stop()
    assert not s.tmp.exists() and st.endpoints["api_udp_port"] == 14543


def test_user_config_gets_a_generated_airframe_with_a_free_id(tmp_path):
    src = Path("configs/paper_pil.toml").read_text()
    cfg_path = tmp_path / "my_quad.toml"
    cfg_path.write_text(src.replace('name = "paper_pil"', 'name = "my_quad"').replace("mass_kg = 2.1 ", "mass_kg = 2.3 "))
    cfg = load_vehicle(cfg_path)
    assert cfg.name == "my_quad"
    a = _fake_build(tmp_path / "b") / "etc" / "init.d-posix" / "airframes"
    (a / "22100_tiltsil_my_quad").write_text("# an older install of this name\n")
    autostart, f = install_airframe(cfg, a)
    assert autostart == 22191 and f.name == "22191_tiltsil_my_quad"  # 22190 is taken
    assert not (a / "22100_tiltsil_my_quad").exists()
    assert parse_airframe(f.read_text()) == parse_airframe(sitl_airframe(cfg))
    assert len(list(a.glob("22191_*"))) == 1


def test_endpoints_follow_px4_rc_mavlink():
    e = Endpoints(2)
    assert (e.sim_port, e.api_port, e.sysid, e.mavsdk_url) == (4562, 14542, 3, "udpin://0.0.0.0:14542")
    assert e.to_dict()["px4_local_udp_ports"] == [14582, 18572] and e.to_dict()["gcs_udp_port"] == 14550


def test_actuator_map_inverts_the_output_functions(pil):
    """SERVO_OUTPUT_RAW PWM -> thrust ratio u^2 and tilt u alpha_max (closed forms of
    vehicle_model.actuator_map); ACTUATOR_OUTPUT_STATUS in tiltsil's layout."""
    from tiltsil.missions.actuator_decode import ActuatorMap

    m = ActuatorMap(pil)
    u = np.array([0.0, 0.25, 0.5, 1.0])
    s = np.array([-1.0, -0.5, 0.0, 0.6])
    f = {f"servo{i + 1}_raw": int(round(1000 + 1000 * u[i])) for i in range(4)}
    f.update({f"servo{i + 5}_raw": int(round(1500 + 500 * s[i])) for i in range(4)})
    thr, tilt, speed = m.decode("SERVO_OUTPUT_RAW", f)
    amax = math.radians(min(pil.tilt.range_deg, 180.0))
    np.testing.assert_allclose(thr, u**2, atol=1e-12)
    np.testing.assert_allclose(tilt, s * amax, atol=1e-12)
    np.testing.assert_allclose(speed, u * pil.rotor.max_speed_rad_s, atol=1e-9)
    f = {"actuator": [1.0, 2.0, 3.0, 4.0, 0.1, 0.2, 0.3, 0.4] + [0.0] * 24}
    thr, tilt, _ = m.decode("ACTUATOR_OUTPUT_STATUS", f)
    np.testing.assert_allclose(thr, np.array([1, 2, 3, 4]) / pil.max_thrust_n)
    np.testing.assert_allclose(tilt, [0.1, 0.2, 0.3, 0.4])
    assert m.pick({"ACTUATOR_OUTPUT_STATUS": f}, tiltsil_layout=False) is None  # PX4's carries PWM
    assert m.pick({"ACTUATOR_OUTPUT_STATUS": f, "SERVO_OUTPUT_RAW": {}}, True)[0] == "SERVO_OUTPUT_RAW"
