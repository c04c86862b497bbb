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
        run = s.prepare()
        s.instance = 3
        px4 = run / "px4"
        # every path PX4 uses is given: data directory (positional, linked as ./etc) and -w
        assert s.px4_command() == [str(px4 / "bin" / "px4"), "-d", "-i", "3", "-w", str(run / "rootfs"), str(px4 / "etc")]
        assert os.readlink(px4 / "bin" / "px4-commander") == "px4"
        assert s.airframe.parent == px4 / "etc" / "init.d-posix" / "airframes"
        assert s.airframe.name == "22100_tiltsil_paper_pil" and s.autostart == 22100  # the shipped file
    finally:
        for p in b.rglob("*"):
            p.chmod(0o755 if p.is_dir() else 0o644)
    assert sorted((str(p), p.stat().st_mtime_ns) for p in b.rglob("*")) == before
    assert not any("tiltsil" in p.name for p in b.rglob("*"))
    st = s.stop()
    assert not s.tmp.exists() and st.endpoints["api_udp_port"] == 14543 and st.run_files == []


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
    """The ports of etc/init.d-posix/px4-rc.mavlink of the shared PX4 v1.15 tree, evaluated by
    the shell for instances 2 and 12 (the API remote port is 14549 above 9)."""
    import subprocess

    rc = Path(__file__).resolve().parents[2] / "shared" / "px4-sitl" / "etc" / "init.d-posix" / "px4-rc.mavlink"
    e = Endpoints(2)
    assert (e.sim_port, e.api_port, e.sysid, e.mavsdk_url) == (4562, 14542, 3, "udpin://0.0.0.0:14542")
    assert e.to_dict()["px4_local_udp_ports"] == [14582, 18572] and e.to_dict()["gcs_udp_port"] == 14550
    assert e.to_dict()["lock_file"] == "/tmp/px4_lock-2" and e.to_dict()["socket_file"] == "/tmp/px4-sock-2"
    if not rc.is_file():
        return
    for n in (2, 12):
        script = f"mavlink() {{ echo \"$@\"; }}; px4_instance={n}; . {rc}"
        lines = subprocess.run(["sh", "-c", script], capture_output=True, text=True, check=True).stdout.splitlines()
        starts = [ln.split() for ln in lines if ln.startswith("start")]
        links = {}
        for a in starts:
            local = int(a[a.index("-u") + 1])
            remote = int(a[a.index("-o") + 1]) if "-o" in a else 14550  # mavlink's default remote port
            links[local] = remote
        want = Endpoints(n).to_dict()["udp_links"]
        assert links == {v["local"]: v["remote"] for v in want.values()}, (n, links)


@pytest.fixture
def lock_dir(tmp_path, monkeypatch):
    from tiltsil.bridge import px4_instances

    monkeypatch.setattr(px4_instances, "LOCK_DIR", tmp_path)
    monkeypatch.setattr(px4_instances, "SELECT_LOCK", tmp_path / "tiltsil-px4-instances.lock")
    return tmp_path


def _hold_lock(path: Path):
    """A child process holding an fcntl write lock on ``path``, as PX4's set_server_running does."""
    import subprocess
    import sys

    code = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o666); "
            "fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB); print('held', flush=True); sys.stdin.read()")
    p = subprocess.Popen([sys.executable, "-c", code, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_instance_locks_pick_the_first_free_and_name_the_holder(lock_dir):
    from tiltsil.bridge.px4_instances import claim, lock_holder

    (lock_dir / "px4_lock-0").write_text("")  # a file left by a killed PX4: free
    assert lock_holder(0) is None and lock_holder(7) is None
    holders = [_hold_lock(lock_dir / f"px4_lock-{n}") for n in (0, 1)]
    try:
        assert [lock_holder(n) for n in (0, 1)] == [h.pid for h in holders]
        c = claim(None)
        assert c.instance == 2
        c.release()
        with pytest.raises(TiltsilError, match=rf"-i 1: PX4 instance 1 is taken: .*px4_lock-1 is held by pid {holders[1].pid}"):
            claim(1)
        assert claim(5).instance == 5
    finally:
        for h in holders:
            h.stdin.close()
            h.wait(10)
    assert lock_holder(0) is None  # the holder is gone: free again


def test_taken_instance_exits_2_fast_naming_the_pid(lock_dir, monkeypatch):
    """``tiltsil sitl -i 1`` with instance 1 taken: exit 2, one line naming the holder, before
    anything is copied or started (the CLI's own lock dir is redirected by the environment)."""
    import subprocess
    import sys
    import time

    h = _hold_lock(lock_dir / "px4_lock-1")
    try:
        code = ("import sys; from tiltsil.bridge import px4_instances as p; from pathlib import Path; "
                f"p.LOCK_DIR = Path({str(lock_dir)!r}); from tiltsil.app.cli import main; "
                "sys.exit(main(sys.argv[1:]))")
        b = _fake_build(lock_dir / "build")
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-c", code, "sitl", "--px4", str(b), "--config", "paper_pil", "-i", "1"],
                           capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
    finally:
        h.stdin.close()
        h.wait(10)
    assert r.returncode == 2 and r.stdout == ""
    assert f"held by pid {h.pid}" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    print(f"exit 2 after {took:.2f} s (incl. interpreter start)")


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


def test_actuator_map_follows_the_output_functions_read_back(pil):
    """A fork's airframe with the servos on outputs 1-4 and the motors on 9..: SERVO_OUTPUT_RAW
    is mapped by the functions PX4 reports, not by tiltsil's generated airframe."""
    from tiltsil.missions.actuator_decode import ActuatorMap

    funcs = {1: 203, 2: 204, 3: 201, 4: 202, 5: 102, 6: 101, 7: 104, 8: 103}
    m = ActuatorMap(pil, funcs)
    f = {f"servo{n}_raw": pwm for n, pwm in zip(range(1, 9), (2000, 1000, 1500, 1750, 2000, 1000, 1500, 1250))}
    thr, tilt, _ = m.decode("SERVO_OUTPUT_RAW", f)
    amax = math.radians(min(pil.tilt.range_deg, 180.0))
    np.testing.assert_allclose(thr, [0.0, 1.0, 0.0625, 0.25], atol=1e-12)  # Motor1 on output 6, ... (u^2)
    np.testing.assert_allclose(tilt, np.array([0.0, 0.5, 1.0, -1.0]) * amax, atol=1e-12)


async def test_output_functions_are_read_by_prefix_in_px4s_order():
    """read_output_functions asks PX4's parameters: PWM_MAIN_FUNCn on the SITL board, HIL_ACT_FUNCn
    first on a board with SYS_HITL 1 (a stand-in parameter table answers, as PARAM_REQUEST_READ)."""
    from tiltsil.missions.actuator_decode import read_output_functions

    class Params:
        def __init__(self, table):
            self.table, self.asked = table, []

        async def param_int(self, name):
            self.asked.append(name)
            return self.table.get(name)

    sitl = Params({"SYS_HITL": 0, **{f"PWM_MAIN_FUNC{n}": 100 + n for n in range(1, 9)}})
    assert await read_output_functions(sitl) == ("PWM_MAIN_FUNC", {n: 100 + n for n in range(1, 9)})
    nuttx = Params({"SYS_HITL": 1, "PWM_MAIN_FUNC1": 0, **{f"HIL_ACT_FUNC{n}": 200 + n for n in range(1, 7)}})
    assert await read_output_functions(nuttx) == ("HIL_ACT_FUNC", {n: 200 + n for n in range(1, 7)})
    assert await read_output_functions(Params({})) is None


def test_hitl_takes_the_non_lockstep_binary_and_refuses_a_lockstep_one(tmp_path):
    """--hitl runs bin-nolockstep/px4 (or a px4_sitl_nolockstep build beside the build); a
    lockstep binary alone is refused with the reason (its clock stands still in HITL)."""
    b = _fake_build(tmp_path / "build" / "px4_sitl_default")
    (b / "bin" / "px4").write_bytes(b"\x7fELF...px4_lockstep_register_component\x00...")
    with pytest.raises(TiltsilError, match="lockstep build, whose clock stands still"):
        Px4Sitl(resolve_build(b), load_vehicle("paper_pil"), hitl=True)
    (b / "bin-nolockstep").mkdir()
    (b / "bin-nolockstep" / "px4").write_bytes(b"\x7fELF...nolockstep\x00")
    s = Px4Sitl(resolve_build(b), load_vehicle("paper_pil"), hitl=True)
    assert s.px4_binary == b / "bin-nolockstep" / "px4"
    run = s.prepare()
    s.instance = 0
    cmd = s.px4_command()
    assert cmd[cmd.index("-s") + 1] == str(run / "px4" / "rcS-hitl") and (run / "px4" / "rcS-hitl").is_file()
    assert (run / "px4" / "bin" / "px4").read_bytes().endswith(b"nolockstep\x00")
    s.stop()
    shared = Path(__file__).resolve().parents[2] / "shared" / "px4-sitl"
    if (shared / "bin-nolockstep" / "px4").is_file():  # the real binaries tell themselves apart
        from tiltsil.bridge.px4_sitl import is_lockstep

        assert is_lockstep(shared / "bin" / "px4") and not is_lockstep(shared / "bin-nolockstep" / "px4")
    with pytest.raises(TiltsilError, match="real time"):
        Px4Sitl(resolve_build(b), load_vehicle("paper_pil"), hitl=True, speed_factor=4)
