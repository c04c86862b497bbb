"""A real PX4 SITL flight through the bridge: PX4's own ULog of it, replayed with the flight's
vehicle config, gives the thrust ratios the bridge recorded from PX4's actuator messages.

PX4 (../shared/px4-sitl or TILTSIL_PX4) on a free instance number (ports 4560+i, 14540+i), the
bridge with ``--record-actuators``, arm + take-off over pymavlink, force-disarm (PX4 closes its
log), then ``tiltsil replay`` of the ULog found under the working directory's ``log/``.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PX4 = Path(os.environ.get("TILTSIL_PX4", ROOT.parent / "shared" / "px4-sitl"))
SPEED = 4


def _free_instance() -> int:
    for i in range(3, 10):
        ok = True
        for port, kind in ((4560 + i, socket.SOCK_STREAM), (14540 + i, socket.SOCK_DGRAM), (14550 + i, socket.SOCK_DGRAM), (18570 + i, socket.SOCK_DGRAM)):
            s = socket.socket(socket.AF_INET, kind)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                ok = False
            finally:
                s.close()
        if ok:
            return i
    pytest.skip("no free PX4 instance ports")


def _wait(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)  # polling an observable condition (not a synchronising sleep)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.skipif(not (PX4 / "bin" / "px4").exists(), reason=f"no PX4 SITL binary at {PX4} (set TILTSIL_PX4)")
def test_px4_sitl_ulog_thrust_ratios_match_the_bridge_record(tmp_path):
    from pymavlink import mavutil

    from tiltsil.logs.replay import replay
    from tiltsil.logs.ulog_source import read_ulog

    inst = _free_instance()
    work = tmp_path / "w"
    shutil.copytree(PX4, work / "px4", symlinks=True)
    for p in (work / "px4").rglob("*"):
        if not p.is_symlink():
            p.chmod(p.stat().st_mode | 0o200)
    for p in (work / "px4" / "bin").glob("px4-*"):
        # PX4's module commands are symlinks to px4; a copy that stored them as files holding
        # the link target ("px4") gets the links back
        if not p.is_symlink() and p.stat().st_size < 64 and p.read_text().strip() == "px4":
            p.unlink()
            p.symlink_to("px4")
    shutil.copy(ROOT / "bridge" / "airframes" / "22100_tiltsil_paper_pil", work / "px4" / "etc" / "init.d-posix" / "airframes")
    rootfs = work / "rootfs"
    rootfs.mkdir()
    (rootfs / "etc").symlink_to("../px4/etc")
    rec = tmp_path / "bridge_actuators.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    bridge = subprocess.Popen([sys.executable, "-m", "tiltsil", "bridge", "--config", "paper_pil", "--instance", str(inst), "--speed-factor", str(SPEED),
                               "--record-actuators", str(rec)], stdout=subprocess.DEVNULL, stderr=open(tmp_path / "bridge.err", "w"),
                              env=env, start_new_session=True)
    px4 = None
    try:
        # (not probed by connecting: the bridge takes one PX4 and refuses a second peer)
        _wait(lambda: "waiting for PX4 SITL" in (tmp_path / "bridge.err").read_text(), 120, "the bridge to listen")
        px4 = subprocess.Popen([str(work / "px4" / "bin" / "px4"), "-d", "-i", str(inst)], cwd=rootfs, stdin=subprocess.DEVNULL,
                               stdout=open(tmp_path / "px4.out", "w"), stderr=subprocess.STDOUT, start_new_session=True,
                               env={**os.environ, "PX4_SIM_MODEL": "tiltsil_paper_pil", "PX4_SIM_SPEED_FACTOR": str(SPEED)})
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + inst}", source_system=245)
        _wait(lambda: m.wait_heartbeat(timeout=1), 180, "PX4's heartbeat")
        M = mavutil.mavlink

        def cmd(c, *p):
            m.mav.command_long_send(m.target_system, m.target_component, c, 0, *(list(p) + [0] * (7 - len(p))))

        def armed():
            cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            return a is not None and a.command == M.MAV_CMD_COMPONENT_ARM_DISARM and a.result == M.MAV_RESULT_ACCEPTED

        _wait(armed, 90, "PX4 to accept arming (ready for takeoff)")
        cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

        def climbed():
            lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1)
            return lp is not None and lp.z < -1.5

        _wait(climbed, 90, "the take-off to climb 1.5 m")
        cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)  # force disarm: PX4 closes the flight's ULog
        logs = _wait(lambda: [p for p in (rootfs / "log").rglob("*.ulg") if p.stat().st_size > 10000] if (rootfs / "log").exists() else None,
                     60, "PX4's ULog")
    finally:
        for p in (px4, bridge):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in (px4, bridge):
            if p is not None:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
    ulg = max(logs, key=lambda p: p.stat().st_size)
    res = replay(ulg, out_dir=tmp_path / "out", config=ROOT / "configs" / "paper_pil.toml", thrust_model=True)
    assert res["source"] == "px4-ulog" and res["topics_used"]["thrust"].split()[0] in ("actuator_motors", "actuator_outputs")
    tr = read_ulog(ulg)
    from tiltsil.config import load_vehicle
    from tiltsil.logs.envelope_check import thrust_ratio_from_motor_outputs

    cfg = load_vehicle(ROOT / "configs" / "paper_pil.toml")
    ratio_log = thrust_ratio_from_motor_outputs(cfg, tr.motor_output.v[:, tr.hover_columns])
    with open(rec) as f:
        rows = [r for r in csv.DictReader(f) if r["armed"] == "1"]
    t_b = np.array([int(r["time_usec"]) for r in rows])
    ratio_b = np.array([[float(r[f"thrust_ratio{i}"]) for i in range(4)] for r in rows])
    order = np.argsort(t_b, kind="stable")
    t_b, ratio_b = t_b[order], ratio_b[order]
    # the bridge's record of the same PX4 step: the first HIL_ACTUATOR_CONTROLS at or after the
    # logged sample (PX4 publishes actuator_motors, then sends the controls in the same step)
    k = np.searchsorted(t_b, tr.motors.t_us)
    ok = (k < len(t_b))
    k = np.clip(k, 0, len(t_b) - 1)
    ok &= (t_b[k] - tr.motors.t_us) <= 4000
    flying = ok & (ratio_log.max(axis=1) > 0.05)
    assert flying.sum() > 50, f"only {flying.sum()} comparable samples"
    rel = np.abs(ratio_log[flying] - ratio_b[k[flying]]) / np.maximum(ratio_b[k[flying]], 0.05)
    assert np.median(rel) < 0.02 and np.percentile(rel, 90) < 0.02, (np.median(rel), np.percentile(rel, 90))
    print(f"PX4 SITL flight: {flying.sum()} samples compared, thrust ratio |log - bridge| / bridge: median {np.median(rel):.2e}, "
          f"90th percentile {np.percentile(rel, 90):.2e}, max {rel.max():.2e}; source {res['topics_used']['thrust']}")
    # the figure replay reports is the log's (PX4 logs actuator_motors below the 250 Hz the bridge sees)
    assert res["tiltsil_thrust_ratio_max"] == pytest.approx(float(ratio_b[k[ok & (ratio_log.max(axis=1) > 0)]].max()), rel=0.02)
