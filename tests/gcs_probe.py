"""A QGroundControl-style probe of a PX4-faced autopilot behind ``tiltsil bridge`` (a test tool).

``python tests/gcs_probe.py --autopilot tiltsil|px4 [--px4 DIR]`` starts ``tiltsil bridge`` and
either ``tiltsil autopilot`` or the real PX4 SITL (a private copy of DIR, the tiltsil airframe
installed) at PX4's standard ports (4560, GCS link 18570 -> 14550), then talks to the GCS link as
a ground station does (pymavlink, sys 255 / comp 190) and prints one JSON object with what it
got. Run it in a private network namespace (``unshare -rn``): the ports are PX4's fixed ones.

What it does, in order (every wait is for a message, with a timeout):

1. GCS HEARTBEAT until the vehicle's HEARTBEAT and a GLOBAL_POSITION_INT (home) arrive.
2. ``MISSION_REQUEST_LIST`` for mission, fence and rally -> the MISSION_COUNTs.
3. Upload (MISSION_COUNT, answer each MISSION_REQUEST_INT with MISSION_ITEM_INT, record the final
   MISSION_ACK) of a mission, a fence and a rally list; then download each back.
4. ``MISSION_SET_CURRENT`` 1 -> the next MISSION_CURRENT.
5. A wrong item (unsupported command) -> the MISSION_ACK result.
6. ``MISSION_CLEAR_ALL`` (all types) -> ACK; the counts again.
7. ``SET_MESSAGE_INTERVAL`` (VFR_HUD at 10 Hz) -> COMMAND_ACK; counts of every message type
   streamed for a few seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)
ITEM_FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4",
               "x", "y", "z", "mission_type")


def find_px4(explicit: str | None = None) -> Path | None:
    """A PX4 SITL build: ``explicit``, ``$TILTSIL_PX4`` or ``../shared/px4-sitl`` (with bin/px4)."""
    for c in (explicit, os.environ.get("TILTSIL_PX4"), str(ROOT.parent / "shared" / "px4-sitl")):
        if c and (Path(c) / "bin" / "px4").exists() and (Path(c) / "etc").is_dir():
            return Path(c)
    return None


def wait_text(path: Path, text: str, timeout_s: float) -> bool:
    """Wait until the file ``path`` contains ``text`` (a process's progress line). A connect to
    the bridge's port would be taken for a PX4 peer, so readiness is read from its log."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.05)  # polling a file for a line (a condition, not a synchronisation sleep)
    return False


class Stack:
    """bridge + autopilot (tiltsil or PX4 SITL) at instance 0's ports; logs in ``work``."""

    def __init__(self, autopilot: str, work: Path, px4: Path | None = None, extra_ap_args=()):
        self.work = work
        # PX4 keeps a lock and a socket per instance in the (shared) /tmp: pick a free instance
        self.instance = next(i for i in range(20, 200) if not Path(f"/tmp/px4_lock-{i}").exists()
                             and not Path(f"/tmp/px4-sock-{i}").exists()) if autopilot == "px4" else 0
        sim_port = 4560 + self.instance
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil"]
        vehicle = str(ROOT / "configs" / "paper_pil.toml")
        self.procs: list[subprocess.Popen] = []
        self.bridge = subprocess.Popen(py + ["bridge", "--config", vehicle, "--link", f"tcp://127.0.0.1:{sim_port}",
                                             "--speed-factor", "1", "--lockstep-timeout-ms", "10000"],
                                       cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                       stderr=open(work / "bridge.stderr", "wb"), start_new_session=True)
        self.procs.append(self.bridge)
        if not wait_text(work / "bridge.stderr", "waiting for PX4", 60):
            raise RuntimeError("bridge did not listen on 4560")
        if autopilot == "px4":
            assert px4 is not None
            cp = work / "px4"
            shutil.copytree(px4, cp, symlinks=True)
            for p in cp.rglob("*"):
                if not p.is_symlink():
                    p.chmod(p.stat().st_mode | 0o200)
            for p in (cp / "bin").glob("px4-*"):  # module clients: symlinks to px4 (restored if the
                if not p.is_symlink() and p.read_bytes().strip() == b"px4":  # folder copied without them:
                    p.unlink()  # 3-byte files naming the target)
                    p.symlink_to("px4")
            shutil.copy(ROOT / "bridge" / "airframes" / "22100_tiltsil_paper_pil", cp / "etc" / "init.d-posix" / "airframes")
            rootfs = work / "rootfs"
            rootfs.mkdir()
            (rootfs / "etc").symlink_to(cp / "etc")
            self.ap = subprocess.Popen([str(cp / "bin" / "px4"), "-i", str(self.instance), "-d"], cwd=rootfs,
                                       env=dict(env, PX4_SIM_MODEL="tiltsil_paper_pil", PX4_SIM_HOST_ADDR="127.0.0.1"),
                                       stdout=open(work / "px4.stdout", "wb"), stderr=subprocess.STDOUT,
                                       start_new_session=True)
        else:
            self.ap = subprocess.Popen(py + ["autopilot", "--config", vehicle, "--quiet", *extra_ap_args], cwd=ROOT,
                                       env=env, stdout=subprocess.DEVNULL, stderr=open(work / "autopilot.stderr", "wb"),
                                       start_new_session=True)
        self.procs.append(self.ap)

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in reversed(self.procs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


class Gcs:
    def __init__(self, port: int = 14550):
        self.c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                            dialect="common")
        self.mav = self.c.mav
        self.tsys = 0
        self.counts: dict[str, int] = {}
        self.statustext: list[str] = []
        self._last_hb = 0.0
        self.servo = None

    def heartbeat(self, force: bool = False) -> None:
        if force or time.monotonic() - self._last_hb >= 1.0:
            self._last_hb = time.monotonic()
            try:
                self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            except OSError:
                pass

    def recv(self, types, timeout_s: float = 5.0, cond=None):
        end = time.monotonic() + timeout_s
        types = {types} if isinstance(types, str) else set(types)
        while time.monotonic() < end:
            self.heartbeat()
            m = self.c.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            t = m.get_type()
            if t == "BAD_DATA":
                continue
            self.counts[t] = self.counts.get(t, 0) + 1
            if t == "STATUSTEXT":
                self.statustext.append(m.text)
            if t == "SERVO_OUTPUT_RAW":
                self.servo = [getattr(m, f"servo{i}_raw") for i in range(1, 17)]
            if t == "HEARTBEAT" and m.get_srcComponent() == 1 and m.autopilot == M.MAV_AUTOPILOT_PX4:
                self.tsys = m.get_srcSystem()
            if t in types and (cond is None or cond(m)):
                return m
        return None


def item_dict(m) -> dict:
    d = {f: getattr(m, f) for f in ITEM_FIELDS}
    for k in ("param1", "param2", "param3", "param4", "z"):
        v = d[k]
        d[k] = None if math.isnan(v) else v
    return d


def upload(g: Gcs, mtype: int, items: list[dict], timeout_s: float = 10.0) -> dict:
    """Upload ``items`` (MISSION_ITEM_INT fields) as ``mtype``; the requests seen and the ACK."""
    g.mav.mission_count_send(g.tsys, 1, len(items), mtype, 0)
    requests = []
    resent = 0
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = g.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), timeout_s=2.0)
        if m is None and not requests and resent < 2:  # as ground stations do: re-send a count left unanswered
            resent += 1
            g.mav.mission_count_send(g.tsys, 1, len(items), mtype, 0)
            continue
        if m is None:
            return {"requests": requests, "ack": None}
        if m.get_type() == "MISSION_ACK":
            return {"requests": requests, "ack": {"type": m.type, "mission_type": m.mission_type,
                                                  "opaque_id": getattr(m, "opaque_id", 0)}}
        requests.append([m.get_type(), m.seq, m.mission_type])
        it = dict(items[m.seq])
        g.mav.mission_item_int_send(g.tsys, 1, m.seq, it["frame"], it["command"], it.get("current", 0),
                                    it.get("autocontinue", 1), it.get("param1", 0.0), it.get("param2", 0.0),
                                    it.get("param3", 0.0), it.get("param4", 0.0), it["x"], it["y"], it["z"], mtype)
    return {"requests": requests, "ack": None}


def download(g: Gcs, mtype: int) -> dict:
    c = None
    for _ in range(3):  # as ground stations do (the mission protocol's timeout and retry): re-request a lost count
        g.mav.mission_request_list_send(g.tsys, 1, mtype)
        c = g.recv("MISSION_COUNT", 2.0, cond=lambda m: m.mission_type == mtype)
        if c is not None:
            break
    if c is None:
        return {"count": None}
    out = {"count": c.count, "opaque_id": getattr(c, "opaque_id", 0), "items": []}
    for seq in range(c.count):
        it = None
        for _ in range(3):  # as ground stations do: re-request a lost item
            g.mav.mission_request_int_send(g.tsys, 1, seq, mtype)
            it = g.recv("MISSION_ITEM_INT", 2.0, cond=lambda m, s=seq: m.seq == s)
            if it is not None:
                break
        if it is None:
            out["error"] = f"no item {seq}"
            return out
        out["items"].append(item_dict(it))
    g.mav.mission_ack_send(g.tsys, 1, M.MAV_MISSION_ACCEPTED, mtype, 0)
    return out


def test_items(lat: int, lon: int) -> dict[int, list[dict]]:
    """A mission (take-off, waypoints with hold/acceptance radius, loiter time, land), a fence
    (a 4-vertex inclusion polygon and a circle) and a rally point, around (lat, lon) [degE7]."""
    d = 900  # ~10 m in degE7 of latitude
    R, G, MIS = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_MISSION
    mission = [
        {"frame": R, "command": M.MAV_CMD_NAV_TAKEOFF, "x": lat, "y": lon, "z": 5.0, "param4": math.nan},
        {"frame": R, "command": M.MAV_CMD_NAV_WAYPOINT, "x": lat + d, "y": lon, "z": 5.0, "param1": 1.0,
         "param2": 0.5, "param4": 90.0},
        {"frame": R, "command": M.MAV_CMD_NAV_WAYPOINT, "x": lat + d, "y": lon + d, "z": 6.0, "param2": 0.5,
         "param4": math.nan},
        {"frame": MIS, "command": M.MAV_CMD_DO_CHANGE_SPEED, "x": 0, "y": 0, "z": 0.0, "param1": 1.0,
         "param2": 3.0, "param3": -1.0},
        {"frame": R, "command": M.MAV_CMD_NAV_LOITER_TIME, "x": lat, "y": lon + d, "z": 6.0, "param1": 2.0},
        {"frame": R, "command": M.MAV_CMD_NAV_LAND, "x": lat, "y": lon, "z": 0.0, "param4": math.nan},
        {"frame": MIS, "command": M.MAV_CMD_NAV_RETURN_TO_LAUNCH, "x": 0, "y": 0, "z": 0.0},
    ]
    fence = [{"frame": M.MAV_FRAME_GLOBAL, "command": M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, "param1": 4.0,
              "x": lat + a * 20 * d, "y": lon + b * 20 * d, "z": 0.0, "autocontinue": 0}
             for a, b in ((-1, -1), (-1, 1), (1, 1), (1, -1))]
    fence.append({"frame": G, "command": M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, "param1": 150.0, "x": lat, "y": lon,
                  "z": 0.0, "autocontinue": 0})
    rally = [{"frame": R, "command": M.MAV_CMD_NAV_RALLY_POINT, "x": lat + 2 * d, "y": lon - d, "z": 10.0}]
    return {M.MAV_MISSION_TYPE_MISSION: mission, M.MAV_MISSION_TYPE_FENCE: fence, M.MAV_MISSION_TYPE_RALLY: rally}


def probe(g: Gcs, stream_s: float = 4.0) -> dict:
    res: dict = {}
    hb = g.recv("HEARTBEAT", 60.0, cond=lambda m: m.get_srcComponent() == 1 and m.autopilot == M.MAV_AUTOPILOT_PX4)
    if hb is None:
        return {"error": "no autopilot HEARTBEAT"}
    res["heartbeat"] = {"type": hb.type, "autopilot": hb.autopilot}
    pos = g.recv("GLOBAL_POSITION_INT", 60.0, cond=lambda m: m.lat != 0)
    if pos is None:
        return {"error": "no GLOBAL_POSITION_INT"}
    lat, lon = pos.lat, pos.lon
    res["empty"] = {}
    for t in TYPES:
        g.mav.mission_request_list_send(g.tsys, 1, t)
        c = g.recv("MISSION_COUNT", 5.0, cond=lambda m, t=t: m.mission_type == t)
        res["empty"][t] = None if c is None else {"count": c.count, "mission_type": c.mission_type,
                                                  "opaque_id": getattr(c, "opaque_id", 0)}
    items = test_items(lat, lon)
    res["sent"] = {t: [item_dict(_as_msg(g, t, s, it)) for s, it in enumerate(items[t])] for t in TYPES}
    res["upload"], res["download"] = {}, {}
    # right after the empty rally list (no ACK sent for a count of 0, as a client may): PX4's link
    # is still "sending"; the upload is refused busy
    res["upload_busy"] = upload(g, M.MAV_MISSION_TYPE_MISSION, items[M.MAV_MISSION_TYPE_MISSION])
    res["download_after_busy"] = download(g, M.MAV_MISSION_TYPE_MISSION)
    for t in (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY, M.MAV_MISSION_TYPE_MISSION):
        res["upload"][t] = upload(g, t, items[t])
        res["download"][t] = download(g, t)
    g.mav.mission_set_current_send(g.tsys, 1, 1)
    cur = g.recv("MISSION_CURRENT", 5.0, cond=lambda m: m.seq == 1)
    res["set_current"] = None if cur is None else {"seq": cur.seq, "total": getattr(cur, "total", None),
                                                   "mission_state": getattr(cur, "mission_state", None)}
    bad = [{"frame": M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, "command": 31000, "x": lat, "y": lon, "z": 5.0}]
    res["bad_item"] = upload(g, M.MAV_MISSION_TYPE_MISSION, bad)
    res["after_bad_count"] = download(g, M.MAV_MISSION_TYPE_MISSION).get("count")
    a = None
    for _ in range(3):  # as ground stations do: re-send a clear whose ACK was lost
        g.mav.mission_clear_all_send(g.tsys, 1, M.MAV_MISSION_TYPE_ALL)
        a = g.recv("MISSION_ACK", 2.0, cond=lambda m: m.mission_type == M.MAV_MISSION_TYPE_ALL)
        if a is not None:
            break
    res["clear_all"] = None if a is None else {"type": a.type, "mission_type": a.mission_type}
    res["after_clear"] = {}
    for t in TYPES:
        res["after_clear"][t] = download(g, t).get("count")
    g.mav.command_long_send(g.tsys, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 74, 100000, 0, 0, 0, 0, 0)
    ack = g.recv("COMMAND_ACK", 5.0, cond=lambda m: m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL)
    res["set_interval_ack"] = None if ack is None else ack.result
    g.counts = {}
    end = time.monotonic() + stream_s
    while time.monotonic() < end:
        g.recv((), timeout_s=max(0.0, end - time.monotonic()))
    res["streams"] = dict(sorted(g.counts.items()))
    res["stream_s"] = stream_s
    res["statustext"] = g.statustext[-20:]
    res["servo_output_raw_last"] = g.servo
    return res


def _as_msg(g: Gcs, mtype: int, seq: int, it: dict):
    return M.MAVLink_mission_item_int_message(g.tsys, 1, seq, it["frame"], it["command"], it.get("current", 0),
                                              it.get("autocontinue", 1), it.get("param1", 0.0), it.get("param2", 0.0),
                                              it.get("param3", 0.0), it.get("param4", 0.0), it["x"], it["y"], it["z"], mtype)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("tiltsil", "px4"), required=True)
    ap.add_argument("--px4", default=None, help="PX4 SITL folder (default TILTSIL_PX4 or ../shared/px4-sitl)")
    ap.add_argument("--stream-s", type=float, default=4.0)
    ap.add_argument("--work", default=None)
    a = ap.parse_args(argv)
    px4 = find_px4(a.px4) if a.autopilot == "px4" else None
    if a.autopilot == "px4" and px4 is None:
        print(json.dumps({"error": "no PX4 SITL build"}))
        return 3
    work = Path(a.work or tempfile.mkdtemp(prefix=f"tiltsil_probe_{a.autopilot}_"))
    work.mkdir(parents=True, exist_ok=True)
    g = Gcs(14550)
    st = Stack(a.autopilot, work, px4)
    try:
        res = probe(g, a.stream_s)
    finally:
        st.stop()
    res["work"] = str(work)
    print(json.dumps(res, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
