"""Issue 16's ground-station cases against a PX4-faced autopilot (a test tool, as
tests/gcs_probe.py, whose stack and helpers it uses): ``python tests/gcs_probe_missions.py
--autopilot tiltsil|px4`` prints one JSON object: for each case the MISSION_ACK / COMMAND_ACK and
the STATUSTEXTs that followed, and mid-mission the modes seen. Run it in a private network and
mount namespace (PX4's fixed ports and /tmp lock files)::

    unshare -rnm sh -c 'mount -t tmpfs none /tmp && ip link set lo up && \\
        .venv/bin/python tests/gcs_probe_missions.py --autopilot px4'

Cases: coordinates out of range at upload (alt 1e38, NaN; lat / lon 2^31 - 1; lat 91 deg), a
waypoint at 1,380 m with GF_MAX_VER_DIST = 500 then MISSION_START, a first waypoint 2 km away,
MISSION_SET_CURRENT out of range, and in flight: MISSION_CLEAR_ALL during leg 1, a 1-item
re-upload during leg 1. docs/autopilot.md records the answers side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gcs_probe import Gcs, Stack, download, find_px4, upload  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

R = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
D = 900  # ~10 m of latitude in degE7


def wp(lat, lon, z, cmd=M.MAV_CMD_NAV_WAYPOINT):
    return {"frame": R, "command": cmd, "x": lat, "y": lon, "z": z, "param4": math.nan}


def texts_after(g: Gcs, n0: int, wait_s: float = 2.0) -> list[str]:
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        g.recv((), timeout_s=0.2)
    return [str(t) for t in g.statustext[n0:]]


def command(g: Gcs, cmd: int, *p) -> int | None:
    p = (list(p) + [0.0] * 7)[:7]
    for _ in range(3):
        g.mav.command_long_send(g.tsys, 1, cmd, 0, *p)
        a = g.recv("COMMAND_ACK", 2.0, cond=lambda m: m.command == cmd)
        if a is not None:
            return a.result
    return None


def param_set(g: Gcs, name: str, value: float) -> float | None:
    g.mav.param_set_send(g.tsys, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    m = g.recv("PARAM_VALUE", 5.0, cond=lambda m: m.param_id == name)
    return None if m is None else m.param_value


def mode_of(hb) -> str:
    main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
    names = {(4, 2): "TAKEOFF", (4, 3): "HOLD", (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (6, 0): "OFFBOARD"}
    return names.get((main, sub), f"{main}.{sub}")


def watch(g: Gcs, seconds: float) -> dict:
    """Modes (in order of appearance), armed state and MISSION_CURRENT seqs over ``seconds``."""
    modes, seqs, armed = [], [], None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = g.recv(("HEARTBEAT", "MISSION_CURRENT"), timeout_s=0.3)
        if m is None:
            continue
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.autopilot == M.MAV_AUTOPILOT_PX4:
            md = mode_of(m)
            if not modes or modes[-1] != md:
                modes.append(md)
            armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        elif m.get_type() == "MISSION_CURRENT":
            if not seqs or seqs[-1] != m.seq:
                seqs.append(m.seq)
    return {"modes": modes, "mission_current": seqs, "armed_at_end": armed}


def fly_to_leg1(g: Gcs, lat: int, lon: int) -> dict:
    items = [wp(lat, lon, 5.0, M.MAV_CMD_NAV_TAKEOFF), wp(lat + 3 * D, lon, 5.0), wp(lat + 3 * D, lon + 3 * D, 5.0),
             wp(lat, lon, 5.0)]
    out = {"upload": upload(g, 0, items)["ack"]}
    command(g, M.MAV_CMD_DO_SET_MODE, 1, 4, 3)  # Hold first (after a landing both stay in Land)
    end = time.monotonic() + 60
    arm = None
    while time.monotonic() < end:  # PX4 needs its EKF and pre-arm checks: retry arming
        arm = command(g, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if arm == M.MAV_RESULT_ACCEPTED:
            break
        g.recv((), timeout_s=1.0)
    out["arm"] = arm
    out["start"] = command(g, M.MAV_CMD_MISSION_START, 0, 0)
    cur = g.recv("MISSION_CURRENT", 90.0, cond=lambda m: m.seq == 1)
    out["reached_leg1"] = cur is not None
    g.recv("GLOBAL_POSITION_INT", 30.0, cond=lambda m: m.lat > lat + D)  # ~10 m along leg 1
    return out


def probe(g: Gcs) -> dict:
    res: dict = {}
    hb = g.recv("HEARTBEAT", 90.0, cond=lambda m: m.get_srcComponent() == 1 and m.autopilot == M.MAV_AUTOPILOT_PX4)
    if hb is None:
        return {"error": "no autopilot HEARTBEAT"}
    pos = g.recv("GLOBAL_POSITION_INT", 90.0, cond=lambda m: m.lat != 0)
    if pos is None:
        return {"error": "no GLOBAL_POSITION_INT"}
    lat, lon = pos.lat, pos.lon
    res["params"] = {k: param_set(g, k, v) for k, v in (("GF_MAX_VER_DIST", 500.0), ("GF_MAX_HOR_DIST", 1000.0))}
    up = {}
    for name, item in (("alt_1e38", wp(lat, lon, 1e38)), ("alt_nan", wp(lat, lon, math.nan)),
                       ("lat_2^31-1", wp(2 ** 31 - 1, lon, 5.0)), ("lon_2^31-1", wp(lat, 2 ** 31 - 1, 5.0)),
                       ("lat_91deg", wp(910_000_000, lon, 5.0))):
        n0 = len(g.statustext)
        a = upload(g, 0, [item])["ack"]
        up[name] = {"ack": None if a is None else a["type"], "stored": download(g, 0).get("count"),
                    "statustext": texts_after(g, n0, 1.0)}
    res["upload"] = up
    feas = {}
    for name, items in (("wp_1380m", [wp(lat + D, lon, 1380.0)]), ("first_wp_2km", [wp(lat + 180 * D, lon, 10.0)])):
        n0 = len(g.statustext)
        a = upload(g, 0, items)["ack"]
        texts_after(g, n0, 1.5)
        feas[name] = {"ack": None if a is None else a["type"], "mission_start": command(g, M.MAV_CMD_MISSION_START, 0, 0),
                      "statustext": texts_after(g, n0, 1.5)}
    res["feasibility"] = feas
    upload(g, 0, [wp(lat + D, lon, 5.0), wp(lat + 2 * D, lon, 5.0)])
    n0 = len(g.statustext)
    g.mav.mission_set_current_send(g.tsys, 1, 7)
    res["set_current_7_of_2"] = {"statustext": texts_after(g, n0, 1.5)}
    # in flight: clear during leg 1
    n0 = len(g.statustext)
    res["clear_mid_mission"] = fly_to_leg1(g, lat, lon)
    g.mav.mission_clear_all_send(g.tsys, 1, M.MAV_MISSION_TYPE_MISSION)
    a = g.recv("MISSION_ACK", 5.0)
    res["clear_mid_mission"]["clear_ack"] = None if a is None else a.type
    res["clear_mid_mission"].update(watch(g, 25.0))
    res["clear_mid_mission"]["statustext"] = [str(t) for t in g.statustext[n0:]]
    command(g, M.MAV_CMD_NAV_LAND)
    watch(g, 15.0)
    command(g, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    # in flight: a 1-item re-upload during leg 1
    n0 = len(g.statustext)
    res["reupload_mid_mission"] = fly_to_leg1(g, lat, lon)
    a = upload(g, 0, [wp(lat - 2 * D, lon - 2 * D, 6.0)])["ack"]
    res["reupload_mid_mission"]["reupload_ack"] = None if a is None else a["type"]
    res["reupload_mid_mission"].update(watch(g, 20.0))
    res["reupload_mid_mission"]["statustext"] = [str(t) for t in g.statustext[n0:]]
    command(g, M.MAV_CMD_NAV_LAND)
    watch(g, 10.0)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("tiltsil", "px4"), required=True)
    ap.add_argument("--px4", default=None)
    a = ap.parse_args(argv)
    px4 = find_px4(a.px4) if a.autopilot == "px4" else None
    if a.autopilot == "px4" and px4 is None:
        print(json.dumps({"error": "no PX4 SITL build"}))
        return 3
    work = Path(tempfile.mkdtemp(prefix=f"tiltsil_probe16_{a.autopilot}_"))
    g = Gcs(14550)
    st = Stack(a.autopilot, work, px4)
    try:
        res = probe(g)
    finally:
        st.stop()
    res["work"] = str(work)
    print(json.dumps(res, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
