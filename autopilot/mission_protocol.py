"""The MAVLink mission protocol as PX4 v1.15 answers it: a pure state machine, messages in ->
messages out, time in integer microseconds of sim time.

PX4 keeps the stored lists (mission, fence, rally) and the current mission item once for the
vehicle, and one transfer state machine per MAVLink link (``MavlinkMissionManager``); here the
same split: :class:`MissionStore` (shared) and :class:`MissionLink` (one per link).
``MissionLink.handle(msg, t_us)`` and ``MissionLink.tick(t_us)`` return the messages to send
back on that link (pymavlink message objects, not yet packed).

What PX4 does, and so this does (checked side by side against the real PX4 SITL by
``tests/test_mission_protocol.py``):

* ``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT`` (0 when nothing is stored), then one
  ``MISSION_ITEM_INT`` per ``MISSION_REQUEST_INT`` (``MISSION_ITEM`` per ``MISSION_REQUEST``),
  ended by the client's ``MISSION_ACK``. A list of 0 leaves the link in the sending state until
  the client's ACK, the next ``MISSION_REQUEST_LIST`` or the 5 s protocol timeout: a
  ``MISSION_COUNT`` (upload) in between is refused with ``MISSION_ACK`` ERROR and the
  STATUSTEXT ``WPM: IGN MISSION_COUNT: Busy``, exactly as PX4 does.
* Upload: ``MISSION_COUNT n`` -> ``MISSION_REQUEST_INT 0..n-1`` (the first one a plain
  ``MISSION_REQUEST`` until the link has seen an ``*_INT`` message, PX4's ``_int_mode``), each
  re-sent after 250 ms without the item, the transfer dropped after 5 s of silence (STATUSTEXT
  ``Operation timeout``); then ``MISSION_ACK`` ACCEPTED. ``n == 0`` clears the list. An item
  PX4 cannot store is refused with PX4's result (UNSUPPORTED, UNSUPPORTED_FRAME, ERROR) and the
  old list is kept.
* Items are stored as PX4 stores them and sent back as PX4 formats them: e.g. a waypoint's
  param3 is dropped and its yaw (param4) comes back wrapped to [0, 360) deg in float32, a fence
  vertex comes back in ``MAV_FRAME_GLOBAL_INT`` with ``autocontinue`` 0, ``current`` marks the
  current mission item in every list. ``opaque_id`` (MAVLink 2 extension, not in pymavlink's
  dialect here) stays 0, as this PX4 build sends it (no checksum).
* ``MISSION_CLEAR_ALL`` (one type or ``MAV_MISSION_TYPE_ALL``) -> ``MISSION_ACK`` ACCEPTED.
* ``MISSION_SET_CURRENT`` -> the current item (``MISSION_CURRENT`` follows from the stream);
  out of range: STATUSTEXT ``WPM: WP CURR CMD: Not in list``.

One extension beyond PX4: mission items in ``MAV_FRAME_LOCAL_NED`` (x, y in m * 1e4, z in m
down, as MISSION_ITEM_INT defines them) are accepted and stored verbatim; PX4 refuses them
(UNSUPPORTED_FRAME).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as M

IDLE, SENDLIST, GETLIST = 0, 1, 2
RETRY_US = 250_000  # MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TIMEOUT_US = 5_000_000  # MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
MAX_COUNT = (2000, 64, 32)  # per MAV_MISSION_TYPE (mission, fence, rally)
MISSIONPLANNER = M.MAV_COMP_ID_MISSIONPLANNER  # 190
SEV_CRITICAL, SEV_INFO = M.MAV_SEVERITY_CRITICAL, M.MAV_SEVERITY_INFO

# commands PX4 takes in a global frame, with the params it keeps (see _global_params)
_WP, _LOITER_UNLIM, _LOITER_TIME, _LAND, _TAKEOFF, _LOITER_TO_ALT = 16, 17, 19, 21, 22, 31
_VTOL_TAKEOFF, _VTOL_LAND = 84, 85
_FENCE_RETURN, _POLY_INC, _POLY_EXC, _CIRC_INC, _CIRC_EXC, _RALLY = 5000, 5001, 5002, 5003, 5004, 5100
_GLOBAL_CMDS = {_WP, _LOITER_UNLIM, _LOITER_TIME, _LAND, _TAKEOFF, _LOITER_TO_ALT, _VTOL_TAKEOFF, _VTOL_LAND,
                195, 4501, _FENCE_RETURN, _POLY_INC, _POLY_EXC, _CIRC_INC, _CIRC_EXC, _RALLY}
_FENCE_RALLY_CMDS = {_POLY_INC, _POLY_EXC, _CIRC_INC, _CIRC_EXC, _RALLY}
# commands PX4 takes in MAV_FRAME_MISSION (no coordinates)
_MISSION_FRAME_CMDS = {177, 178, 179, 189, 203, 206, 204, 205, 1000, 532, 1001, 2000, 2001, 2500, 2501, 200, 214,
                       260, 530, 534, 3000, 93, 20, 213, 197, 112, 114, 187, 42600, 211, 80, 201}
_LOCAL_NAV_CMDS = {_WP, _LOITER_UNLIM, _LOITER_TIME, _LAND, _TAKEOFF}

_F32_DEG2RAD = np.float32(np.float32(math.pi) / np.float32(180.0))
_F32_RAD2DEG = np.float32(np.float32(180.0) / np.float32(math.pi))
_F32_2PI = np.float32(2.0 * math.pi)


def wrap_deg_px4(deg: float) -> float:
    """PX4's ``degrees(wrap_2pi(radians(deg)))`` in float32 (how a stored yaw comes back)."""
    with np.errstate(over="ignore", invalid="ignore"):
        x = np.float32(deg) * _F32_DEG2RAD
        if not (np.float32(0.0) <= x < _F32_2PI):
            inv = np.float32(1.0) / _F32_2PI
            x = x - _F32_2PI * np.float32(math.floor(x * inv)) if math.isfinite(x) else x
        return float(np.float32(x * _F32_RAD2DEG))


def _int(v: float, scale: float = 1.0) -> int:
    """round(v * scale) as an int32 (0 for NaN, clamped for huge values: hostile input)."""
    if not math.isfinite(v):
        return 0
    return int(max(-2**31, min(2**31 - 1, round(v * scale))))


@dataclass(frozen=True)
class Item:
    """One stored item, in the form PX4 sends it back (``MISSION_ITEM_INT`` fields but ``seq``,
    ``current`` and the targets)."""

    frame: int
    command: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @property
    def is_global(self) -> bool:
        return self.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                              M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

    @property
    def relative_alt(self) -> bool:
        return self.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def _f32(v: float) -> float:
    return float(np.float32(v))


def parse_item(m, mission_type: int, int_mode: bool) -> Item | int:
    """PX4's ``parse_mavlink_mission_item`` + ``format_mavlink_mission_item``: the stored form of
    an uploaded MISSION_ITEM(_INT) ``m``, or the MAV_MISSION_RESULT refusing it."""
    frame, cmd = int(m.frame), int(m.command)
    p1, p2, p3, p4 = (float(m.param1), float(m.param2), float(m.param3), float(m.param4))
    ac = int(m.autocontinue)
    is_int = m.get_type() == "MISSION_ITEM_INT"
    if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT) or (
            int_mode and frame in (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)):
        if cmd not in _GLOBAL_CMDS:
            return M.MAV_MISSION_UNSUPPORTED
        if is_int:
            lat, lon = int(m.x), int(m.y)
        else:
            lat, lon = _int(float(m.x), 1e7), _int(float(m.y), 1e7)
        relative = frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if cmd == _WP:
            q = (p1, p2, 0.0, wrap_deg_px4(p4))
        elif cmd == _LOITER_UNLIM:
            q = (0.0, 0.0, p3, wrap_deg_px4(p4))
        elif cmd == _LOITER_TIME:
            q = (p1, 1.0 if p2 > 0 else 0.0, p3, 1.0 if p4 > 0 else 0.0)
        elif cmd == _LAND:
            q = (0.0, p2, 0.0, wrap_deg_px4(p4))
        elif cmd in (_TAKEOFF, _VTOL_TAKEOFF, _VTOL_LAND):
            q = (0.0, 0.0, 0.0, wrap_deg_px4(p4))
        elif cmd == _LOITER_TO_ALT:
            q = (1.0 if p1 > 0 else 0.0, p2, 0.0, 1.0 if p4 > 0 else 0.0)
        elif cmd in (_POLY_INC, _POLY_EXC):
            q = (float(_int(p1 + 0.5 if math.isfinite(p1) else 0.0) & 0xFFFF), 0.0, 0.0, 0.0)
        elif cmd in (_CIRC_INC, _CIRC_EXC):
            q = (p1, 0.0, 0.0, 0.0)
        else:
            q = (0.0, 0.0, 0.0, 0.0)
        if mission_type == M.MAV_MISSION_TYPE_FENCE:  # PX4 keeps no altitude reference / autocontinue
            relative, ac = False, 0
        if int_mode:
            out_frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if relative else M.MAV_FRAME_GLOBAL_INT
        else:
            out_frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if relative else M.MAV_FRAME_GLOBAL
        return Item(out_frame, cmd, ac, *q, lat, lon, _f32(m.z))
    if frame == M.MAV_FRAME_MISSION:
        if cmd not in _MISSION_FRAME_CMDS or (cmd in (80, 201) and _int(p1) not in (0, 1, 2)):
            return M.MAV_MISSION_INVALID_PARAM1 if cmd in (80, 201) else M.MAV_MISSION_UNSUPPORTED
        x, y = (int(m.x), int(m.y)) if is_int else (_int(float(m.x)), _int(float(m.y)))
        if cmd == 177:  # DO_JUMP: index and repeat count kept as integers
            p1, p2 = float(_int(p1) & 0xFFFF), float(_int(p2) & 0xFFFF)
        return Item(frame, cmd, ac, p1, p2, p3, p4, x, y, _f32(m.z))
    if frame == M.MAV_FRAME_LOCAL_NED and mission_type == M.MAV_MISSION_TYPE_MISSION and cmd in _LOCAL_NAV_CMDS:
        x, y = (int(m.x), int(m.y)) if is_int else (_int(float(m.x), 1e4), _int(float(m.y), 1e4))
        return Item(frame, cmd, ac, p1, p2, p3, p4, x, y, _f32(m.z))  # tiltsil extension (see module doc)
    return M.MAV_MISSION_UNSUPPORTED_FRAME


#: altitudes beyond this magnitude [m] are refused at upload (a stated bound; the geofence,
#: checked after upload, is the real limit)
ALT_LIMIT_M = 100_000.0
_GLOBAL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                  M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def coordinate_refusal(m) -> tuple[int, str] | None:
    """Beyond PX4 (which stores lat 214 deg): the MAV_MISSION_RESULT and a one-line reason
    refusing an item whose latitude, longitude or altitude is not finite or out of range, or
    None. Items without coordinates (``MAV_FRAME_MISSION``) are not checked here."""
    frame = int(m.frame)
    seq = int(m.seq)
    z = float(m.z)
    if frame in _GLOBAL_FRAMES:
        if m.get_type() == "MISSION_ITEM_INT":
            lat, lon = int(m.x) * 1e-7, int(m.y) * 1e-7
        else:
            lat, lon = float(m.x), float(m.y)
        if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
            return M.MAV_MISSION_INVALID_PARAM5_X, f"item {seq}: latitude {lat:.7g} not in [-90, 90]"
        if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
            return M.MAV_MISSION_INVALID_PARAM6_Y, f"item {seq}: longitude {lon:.7g} not in [-180, 180]"
    elif frame == M.MAV_FRAME_LOCAL_NED:
        for code, v in ((M.MAV_MISSION_INVALID_PARAM5_X, float(m.x)), (M.MAV_MISSION_INVALID_PARAM6_Y, float(m.y))):
            if not math.isfinite(v):
                return code, f"item {seq}: x/y {v} not finite"
    else:
        return None
    if not (math.isfinite(z) and abs(z) <= ALT_LIMIT_M):
        return M.MAV_MISSION_INVALID_PARAM7, f"item {seq}: altitude {z:.4g} m not in +-{ALT_LIMIT_M:.0f}"
    return None


@dataclass
class MissionStore:
    """What PX4 keeps once per vehicle: the three lists and the current mission item.
    ``version`` counts changes of the mission list (the flight logic restarts on a change)."""

    lists: dict[int, list[Item]] = field(default_factory=lambda: {0: [], 1: [], 2: []})
    current_seq: int = 0
    transfer_in_progress: bool = False  # an upload on some link (PX4's static flag)
    version: int = 0
    fence_version: int = 0  # counts changes of the fence and rally lists
    set_current_requests: list[int] = field(default_factory=list)  # for the flight logic

    def count(self, mtype: int) -> int:
        return len(self.lists.get(mtype, ()))

    def replace(self, mtype: int, items: list[Item], current: int = 0) -> None:
        self.lists[mtype] = list(items)
        if mtype == M.MAV_MISSION_TYPE_MISSION:  # PX4: the uploaded item marked current, else -1
            self.current_seq = current if 0 <= current < len(items) else (-1 if items else 0)
            self.version += 1
        else:
            self.fence_version += 1

    @property
    def mission(self) -> list[Item]:
        return self.lists[M.MAV_MISSION_TYPE_MISSION]


class MissionLink:
    """PX4's ``MavlinkMissionManager`` for one link: ``handle`` / ``tick`` -> messages to send."""

    def __init__(self, store: MissionStore, sysid: int, compid: int = 1):
        self.store = store
        self.sysid, self.compid = sysid, compid
        self.state = IDLE
        self.mtype = M.MAV_MISSION_TYPE_MISSION
        self.int_mode = False
        self.seq = 0  # _transfer_seq
        self.count = 0  # _transfer_count
        self.partner = (0, 0)
        self.t_sent = 0
        self.t_recv = 0
        self._staged: list[Item] = []
        self._staged_current = -1

    # ------------------------------------------------------------------ helpers
    def _for_us(self, m) -> bool:
        return m.target_system == self.sysid and m.target_component in (self.compid, MISSIONPLANNER, 0)

    @staticmethod
    def _text(text: str, severity: int = SEV_CRITICAL):
        return M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)

    def _ack(self, to: tuple[int, int], result: int, mtype: int | None = None):
        return M.MAVLink_mission_ack_message(to[0], to[1], result, self.mtype if mtype is None else mtype)

    def _request(self, t: int):
        self.t_sent = t
        sys_, comp = self.partner
        if self.int_mode:
            return M.MAVLink_mission_request_int_message(sys_, comp, self.seq, self.mtype)
        return M.MAVLink_mission_request_message(sys_, comp, self.seq, self.mtype)

    def _item_msg(self, seq: int, t: int):
        it = self.store.lists.get(self.mtype, [])[seq]
        self.t_sent = t
        cur = 1 if seq == self.store.current_seq else 0
        sys_, comp = self.partner
        if self.int_mode:
            return M.MAVLink_mission_item_int_message(sys_, comp, seq, it.frame, it.command, cur, it.autocontinue,
                                                      it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
                                                      self.mtype)
        if it.is_global:
            x, y = it.x * 1e-7, it.y * 1e-7
        elif it.frame == M.MAV_FRAME_LOCAL_NED:
            x, y = it.x * 1e-4, it.y * 1e-4
        else:
            x, y = float(it.x), float(it.y)
        frame = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL,
                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT}.get(it.frame, it.frame)
        return M.MAVLink_mission_item_message(sys_, comp, seq, frame, it.command, cur, it.autocontinue, it.param1,
                                              it.param2, it.param3, it.param4, x, y, it.z, self.mtype)

    def _src(self, m) -> tuple[int, int]:
        return (m.get_srcSystem(), m.get_srcComponent())

    # ------------------------------------------------------------------ input
    def handle(self, m, t: int) -> list:
        """One received message (any type; non-mission messages give ``[]``)."""
        typ = m.get_type()
        if typ == "MISSION_REQUEST_INT":
            self.int_mode = True
            typ = "MISSION_REQUEST"
        elif typ == "MISSION_REQUEST":
            self.int_mode = False
        elif typ == "MISSION_ITEM_INT":
            self.int_mode = True
            typ = "MISSION_ITEM"
        elif typ == "MISSION_ITEM":
            self.int_mode = False
        fn = {"MISSION_REQUEST_LIST": self._on_request_list, "MISSION_REQUEST": self._on_request,
              "MISSION_COUNT": self._on_count, "MISSION_ITEM": self._on_item, "MISSION_ACK": self._on_ack,
              "MISSION_CLEAR_ALL": self._on_clear_all, "MISSION_SET_CURRENT": self._on_set_current}.get(typ)
        if fn is None or not self._for_us(m):
            return []
        return fn(m, t)

    def _on_request_list(self, m, t: int) -> list:
        mtype = int(getattr(m, "mission_type", 0))
        if self.seq == self.store.count(self.mtype):  # all sent, the ACK may have been lost
            self.state = IDLE
        if self.state == IDLE or (self.state == SENDLIST and self.mtype == mtype and self._src(m) == self.partner):
            self.t_recv = t
            self.state = SENDLIST
            self.mtype = mtype
            self.seq = 0
            self.count = self.store.count(mtype)
            self.partner = self._src(m)
            self.t_sent = t
            return [M.MAVLink_mission_count_message(self.partner[0], self.partner[1], self.count, mtype)]
        return [self._text("Mission download request ignored, already active\t", SEV_INFO)]

    def _on_request(self, m, t: int) -> list:
        if self._src(m) != self.partner:
            return [self._text("WPM: REJ. CMD: partner id mismatch\t")]
        if self.state == IDLE:
            return []  # PX4 ignores it silently (buggy OSDs)
        if self.state != SENDLIST:
            return [self._text("WPM: REJ. CMD: Busy\t")]
        if int(getattr(m, "mission_type", 0)) != self.mtype:
            return []
        self.t_recv = t
        seq = int(m.seq)
        if seq == self.seq and self.seq < self.count:
            self.seq += 1
        elif seq == self.seq - 1:
            pass  # asked again
        else:
            self.state = IDLE
            return [self._ack(self.partner, M.MAV_MISSION_ERROR), self._text("WPM: REJ. CMD: Req. WP was unexpected\t")]
        if seq < self.store.count(self.mtype):
            return [self._item_msg(seq, t)]
        self.state = IDLE
        return [self._ack(self.partner, M.MAV_MISSION_ERROR), self._text("WPM: REJ. CMD: Req. WP was unexpected\t")]

    def _on_count(self, m, t: int) -> list:
        src = self._src(m)
        mtype = int(getattr(m, "mission_type", 0))
        n = int(m.count)
        if self.state == IDLE:
            self.t_recv = t
            if self.store.transfer_in_progress:  # an upload on another link
                return [self._ack(src, M.MAV_MISSION_ERROR)]
            self.store.transfer_in_progress = True
            self.partner = src
            self.mtype = mtype
            if mtype not in (0, 1, 2):
                self.store.transfer_in_progress = False
                return [self._ack(src, M.MAV_MISSION_INVALID)]
            if n > MAX_COUNT[mtype]:
                self.store.transfer_in_progress = False
                return [self._ack(src, M.MAV_MISSION_NO_SPACE)]
            if n == 0:
                self.store.replace(mtype, [])
                self.store.transfer_in_progress = False
                return [self._ack(src, M.MAV_MISSION_ACCEPTED)]
            self.state = GETLIST
            self.seq = 0
            self.count = n
            self._staged = []
            self._staged_current = -1
        elif self.state == GETLIST:
            self.t_recv = t
            if src != self.partner:
                return [self._ack(src, M.MAV_MISSION_ERROR)]
            if self.seq != 0:
                return [self._text("WPM: REJ. CMD: Busy\t"), self._ack(self.partner, M.MAV_MISSION_ERROR)]
        else:
            return [self._text("WPM: IGN MISSION_COUNT: Busy\t"), self._ack(src, M.MAV_MISSION_ERROR)]
        return [self._request(t)]

    def _on_item(self, m, t: int) -> list:
        if self._src(m) != self.partner:
            return [self._text("REJ. MIS ITEM: partner id mismatch\t")]
        if int(getattr(m, "mission_type", 0)) != self.mtype:
            return [self._ack(self.partner, M.MAV_MISSION_ERROR)]
        seq = int(m.seq)
        if self.state == GETLIST:
            self.t_recv = t
            if seq != self.seq:
                return []  # not the expected one: ignored (the retry asks again)
        elif self.state == IDLE:
            if self.seq == seq + 1:  # a repeat of the last item: our ACK was lost
                return [self._ack(self.partner, M.MAV_MISSION_ACCEPTED)]
            return [self._text("IGN MISSION_ITEM: No transfer\t"), self._ack(self.partner, M.MAV_MISSION_ERROR)]
        else:
            return [self._text("IGN MISSION_ITEM: Busy\t"), self._ack(self.partner, M.MAV_MISSION_ERROR)]
        bad_coord = coordinate_refusal(m)
        if bad_coord is not None:  # beyond PX4 (docs/autopilot.md): the old list is kept
            self.state = IDLE
            self.store.transfer_in_progress = False
            return [self._text("IGN MISSION_ITEM: Invalid item\t"), self._text(bad_coord[1][:50]),
                    self._ack(self.partner, bad_coord[0])]
        it = parse_item(m, self.mtype, self.int_mode)
        if isinstance(it, int):
            self.state = IDLE
            self.store.transfer_in_progress = False
            return [self._text("IGN MISSION_ITEM: Invalid item\t"), self._ack(self.partner, it)]
        bad = (self.mtype == M.MAV_MISSION_TYPE_MISSION and it.command in _FENCE_RALLY_CMDS) or (
            self.mtype == M.MAV_MISSION_TYPE_FENCE and it.command in (_POLY_INC, _POLY_EXC) and it.param1 < 3)
        if bad:
            self.state = IDLE
            self.store.transfer_in_progress = False
            return [self._ack(self.partner, M.MAV_MISSION_ERROR)]
        if m.current:
            self._staged_current = seq
        self._staged.append(it)
        self.seq = seq + 1
        if self.seq == self.count:
            self.store.replace(self.mtype, self._staged, self._staged_current)
            self.state = IDLE
            self.store.transfer_in_progress = False
            return [self._ack(self.partner, M.MAV_MISSION_ACCEPTED)]
        return [self._request(t)]

    def _on_ack(self, m, t: int) -> list:
        if self._src(m) != self.partner:
            return [self._text("REJ. WP CMD: partner id mismatch\t")]
        if self.state == SENDLIST and self.mtype == int(getattr(m, "mission_type", 0)):
            self.t_recv = t
            self.state = IDLE
        elif self.state == GETLIST:
            if int(m.type) == M.MAV_MISSION_UNSUPPORTED:  # the other item encoding, then
                self.int_mode = not self.int_mode
                return [self._request(t)]
            if int(m.type) == M.MAV_MISSION_OPERATION_CANCELLED:
                self.state = IDLE
                self.store.transfer_in_progress = False
        return []

    def _on_clear_all(self, m, t: int) -> list:
        if self.state != IDLE:
            return [self._text("WPM: IGN CLEAR CMD: Busy\t")]
        self.t_recv = t
        mtype = int(getattr(m, "mission_type", 0))
        self.mtype = mtype
        for k in ((0, 1, 2) if mtype == M.MAV_MISSION_TYPE_ALL else (mtype,)):
            if k in (0, 1, 2):
                self.store.replace(k, [])
        return [self._ack(self._src(m), M.MAV_MISSION_ACCEPTED)]

    def _on_set_current(self, m, t: int) -> list:
        if self.state != IDLE:
            return [self._text("WPM: IGN WP CURR CMD: Busy\t")]
        self.t_recv = t
        seq = int(m.seq)
        if seq < self.store.count(M.MAV_MISSION_TYPE_MISSION):
            self.store.current_seq = seq
            self.store.set_current_requests.append(seq)
            return []
        return [self._text("WPM: WP CURR CMD: Not in list\t")]

    # ------------------------------------------------------------------ time
    def tick(self, t: int) -> list:
        """Retries and timeouts due at sim time ``t``."""
        if self.state == GETLIST and self.t_sent > 0 and t - self.t_sent > RETRY_US:
            return [self._request(t)]
        if self.state != IDLE and self.t_recv > 0 and t - self.t_recv > TIMEOUT_US:
            self.state = IDLE
            self.store.transfer_in_progress = False
            return [self._text("Operation timeout\t")]
        if self.state == IDLE:
            self.t_sent = self.t_recv = 0
        return []
