"""Make the small PX4 SIH ULogs in tests/data/ (fixed-wing and tailsitter VTOL flights).

``python tests/data/make_sih_ulogs.py [--px4 DIR] [--out tests/data]`` flies each of PX4's
SIH airframes (the simulator runs inside PX4, no outside simulator): ``sihsim_airplane``
(10041, fixed wing: 1 motor, aileron/elevator/rudder) and ``sihsim_xvert`` (10042, tailsitter
VTOL: 2 motors, 2 elevons). For each: a private copy of the PX4 SITL tree, a fresh working
directory, a logger topic list (``etc/logging/logger_topics.txt``: only what tiltsil reads, at
reduced rates, so the log stays small), then over pymavlink: wait for the vehicle, upload a
mission (take-off, two waypoints, loiter), arm, start the mission, wait until it reached the
second waypoint (on telemetry, with a time-out), disarm by force (PX4 closes the ULog), stop
PX4, copy the ULog to ``<out>/sih_<model>.ulg``.

PX4's ports are fixed: run it in a private network + mount namespace::

    unshare -rnm sh -c 'mount -t tmpfs none /tmp && ip link set lo up && \
        .venv/bin/python tests/data/make_sih_ulogs.py'
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
os.environ.setdefault("MAVLINK20", "1")

#: logged topics (interval ms): what tiltsil.logs.ulog_source reads, plus the mode
TOPICS = """actuator_motors 50
actuator_servos 50
actuator_outputs 50
vehicle_attitude 100
vehicle_attitude_setpoint 100
vehicle_local_position 200
trajectory_setpoint 200
vehicle_global_position 500
sensor_gps 1000
vehicle_status 1000
vtol_vehicle_status 1000
event 0
"""
#: appended to the private copy's airframe file: log from arming to disarming only; no mission
#: landing required (the flight ends by a forced disarm); the failure detector's attitude
#: limits off (a tailsitter passes 60 deg of pitch in its transition)
EXTRA_PARAMS = """
param set-default SDLOG_MODE 0
param set-default MIS_TKO_LAND_REQ 0
param set-default FD_FAIL_R 0
param set-default FD_FAIL_P 0
"""

#: (airframe name, autostart, mission: list of (command, lat offset m north, east, alt m))
FLIGHTS = {
    "airplane": ("sihsim_airplane", 10041, [("takeoff", 0, 0, 30), ("wp", 250, 0, 40), ("wp", 250, 250, 40), ("loiter", 0, 0, 40)]),
    "xvert": ("sihsim_xvert", 10042, [("takeoff", 0, 0, 10), ("wp", 25, 0, 12), ("wp", 25, 25, 12), ("loiter", 0, 0, 12)]),
    # tiltsil's own airframe (CA_AIRFRAME 8, multirotor with tilt: 4 motors, 4 tilt servos) flown
    # against ``tiltsil bridge`` (the simulator outside PX4)
    "tiltsil": ("tiltsil_paper_pil", 22100, [("takeoff", 0, 0, 5), ("wp", 8, 0, 5), ("wp", 8, 8, 5), ("loiter", 0, 0, 5)]),
}


def _wait(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
    raise SystemExit(f"timed out waiting for {what}")


def private_px4(src: Path, work: Path) -> tuple[Path, Path]:
    """A writable copy of the PX4 tree and a fresh working directory (rootfs) beside it."""
    shutil.copytree(src, work / "px4", symlinks=True)
    for p in (work / "px4").rglob("*"):
        if not p.is_symlink():
            p.chmod(p.stat().st_mode | 0o200)
    for p in (work / "px4" / "bin").glob("px4-*"):
        # PX4's module commands are symlinks to px4; a copy holding them as files with the link
        # target ("px4") gets the links back
        if not p.is_symlink() and p.stat().st_size < 64 and p.read_text().strip() == "px4":
            p.unlink()
            p.symlink_to("px4")
    rootfs = work / "rootfs"
    rootfs.mkdir()
    (rootfs / "etc").symlink_to("../px4/etc")
    (work / "px4" / "etc" / "logging").mkdir(exist_ok=True)
    (work / "px4" / "etc" / "logging" / "logger_topics.txt").write_text(TOPICS)
    return work / "px4", rootfs


def add_params(px4: Path, autostart: int, extra: list[str] = ()) -> None:
    af = next((px4 / "etc" / "init.d-posix" / "airframes").glob(f"{autostart}_*"))
    more = "".join(f"param set-default {kv.replace('=', ' ')}\n" for kv in extra)
    af.write_text(af.read_text() + EXTRA_PARAMS + more)


def fly(model: str, px4_src: Path, out: Path, speed: int, work_root: str | None = None, timeout: float = 240.0,
        params: list[str] = ()) -> Path:
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as M

    name, autostart, plan = FLIGHTS[model]
    work = Path(tempfile.mkdtemp(prefix=f"sih_{model}_", dir=work_root))
    px4, rootfs = private_px4(px4_src, work)
    if model != "tiltsil":
        add_params(px4, autostart, params)
    bridge = None
    if model == "tiltsil":
        shutil.copy(ROOT / "bridge" / "airframes" / "22100_tiltsil_paper_pil", px4 / "etc" / "init.d-posix" / "airframes")
        add_params(px4, autostart, params)
        berr = work / "bridge.err"
        bridge = subprocess.Popen([sys.executable, "-m", "tiltsil", "bridge", "--config", "paper_pil", "--speed-factor", str(speed)],
                                  stdout=subprocess.DEVNULL, stderr=open(berr, "w"), start_new_session=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        _wait(lambda: "waiting for PX4 SITL" in berr.read_text(), 120, "the bridge to listen")
    log = open(work / "px4.out", "w")
    proc = subprocess.Popen([str(px4 / "bin" / "px4"), "-d"], cwd=rootfs, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, env={**os.environ, "PX4_SYS_AUTOSTART": str(autostart), "PX4_SIM_SPEED_FACTOR": str(speed)})
    try:
        m = mavutil.mavlink_connection("udpin:127.0.0.1:14540", source_system=245)
        _wait(lambda: m.wait_heartbeat(timeout=1), 120, "PX4's heartbeat")
        home = _wait(lambda: m.recv_match(type="HOME_POSITION", blocking=True, timeout=1) or _req_home(m), 180, "a home position")
        lat0, lon0, _alt0 = home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3
        items = []
        for seq, (kind, n, e, alt) in enumerate(plan):
            cmd = {"takeoff": M.MAV_CMD_NAV_TAKEOFF, "wp": M.MAV_CMD_NAV_WAYPOINT, "loiter": M.MAV_CMD_NAV_LOITER_UNLIM}[kind]
            if model == "xvert" and kind == "takeoff":
                cmd = M.MAV_CMD_NAV_VTOL_TAKEOFF
            lat = lat0 + math.degrees(n / 6_378_137.0)
            lon = lon0 + math.degrees(e / (6_378_137.0 * math.cos(math.radians(lat0))))
            p1 = 15.0 if (kind == "takeoff" and model == "airplane") else 0.0  # fixed-wing take-off pitch
            items.append((seq, cmd, p1, int(lat * 1e7), int(lon * 1e7), float(alt)))
        m.mav.mission_count_send(m.target_system, m.target_component, len(items), M.MAV_MISSION_TYPE_MISSION)
        while True:
            r = m.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=10)
            if r is None:
                raise SystemExit("mission upload: no answer")
            if r.get_type() == "MISSION_ACK":
                if r.type != 0:
                    raise SystemExit(f"mission refused: {r.type}")
                break
            seq, cmd, p1, lat, lon, alt = items[r.seq]
            m.mav.mission_item_int_send(m.target_system, m.target_component, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1,
                                        p1, 0, 0, math.nan, lat, lon, alt, M.MAV_MISSION_TYPE_MISSION)

        def command(c, *p):
            m.mav.command_long_send(m.target_system, m.target_component, c, 0, *(list(p) + [0] * (7 - len(p))))
            a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            return a is not None and a.command == c and a.result == M.MAV_RESULT_ACCEPTED

        _wait(lambda: command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), 120, "PX4 to accept arming")
        _wait(lambda: command(M.MAV_CMD_MISSION_START, 0, len(items) - 1), 30, "the mission to start")

        def reached():
            r = m.recv_match(type=["MISSION_ITEM_REACHED", "HEARTBEAT"], blocking=True, timeout=1)
            if r is not None and r.get_type() == "HEARTBEAT" and r.get_srcComponent() == 1 and not (r.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED):
                raise SystemExit("PX4 disarmed during the mission")
            return r is not None and r.get_type() == "MISSION_ITEM_REACHED" and r.seq >= 2

        try:
            _wait(reached, timeout, "the mission's second waypoint")  # (a flight that never gets there ends at the time-out)
        except SystemExit as e:
            print(f"{model}: {e}; the log ends there", file=sys.stderr)
            if "disarmed" in str(e):
                return _finish(proc, rootfs, work, out, model)
        command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)  # force disarm: PX4 closes the ULog

        def disarmed():
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            return hb is not None and hb.get_srcComponent() == 1 and not (hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

        _wait(disarmed, 30, "PX4 to disarm")
    finally:
        _stop(proc)
        if bridge is not None:
            _stop(bridge)
    return _finish(proc, rootfs, work, out, model)


def _stop(proc) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)


def _finish(proc, rootfs: Path, work: Path, out: Path, model: str) -> Path:
    _stop(proc)
    ulgs = list((rootfs / "log").rglob("*.ulg")) if (rootfs / "log").exists() else []
    if not ulgs:
        raise SystemExit(f"PX4 wrote no ULog (see {work / 'px4.out'})")
    src = max(ulgs, key=lambda p: p.stat().st_size)
    dst = out / f"sih_{model}.ulg"
    shutil.copyfile(src, dst)
    return dst


def _req_home(m):
    from pymavlink.dialects.v20 import common as M

    m.mav.command_long_send(m.target_system, m.target_component, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
    return None


def main() -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # (PX4 is stopped in fly's finally)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", default=str(ROOT.parent / "shared" / "px4-sitl"))
    ap.add_argument("--out", default=str(ROOT / "tests" / "data"))
    ap.add_argument("--speed", type=int, default=4)
    ap.add_argument("--work", default=None, help="parent of the temporary PX4 copies (default: the temp dir)")
    ap.add_argument("--timeout", type=float, default=240.0, help="wall seconds to wait for the second waypoint before ending the flight")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="extra parameter default (repeatable)")
    ap.add_argument("models", nargs="*", default=list(FLIGHTS))
    a = ap.parse_args()
    for model in a.models:
        p = fly(model, Path(a.px4), Path(a.out), a.speed, a.work, timeout=a.timeout, params=a.param)
        print(f"{p}: {p.stat().st_size} bytes", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
