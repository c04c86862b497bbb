"""SITL transport: the TCP server PX4's ``simulator_mavlink`` connects to (thin; the protocol
is :class:`bridge.session.LockstepSession`).

One peer at a time. When it goes away (EOF, reset, or a send that cannot complete within
``send_timeout_s``) its session ends, and the next PX4 that connects gets a fresh session with
fresh physics from ``make_physics(peer_index)`` -- the vehicle back at its initial state and sim
time restarting from 0 (a new PX4 process takes its clock from the first HIL_SENSOR).
A second PX4 connecting while one is active is refused (accepted and closed, logged once) --
after ``REFUSE_AFTER_S``: a PX4 that closes and reconnects at once has its new connection
waiting in the backlog while the old one's EOF is read, and is then accepted, not refused.
A peer that has sent no valid MAVLink frame within ``idle_timeout_s`` of wall time after it
connected (a port scanner, a wrong protocol) is dropped, so it cannot hold the port.

The one PX4 slot cannot be held by a peer that is not a PX4 (slowloris, many connections at
once, a half-open socket): a new connection *replaces* the current peer when that peer has sent
no valid MAVLink frame yet, or no HIL_ACTUATOR_CONTROLS for ``PREEMPT_AFTER_S`` (a PX4 answers
every HIL_SENSOR within milliseconds); the replaced session is counted (``preempted_peers``,
fault ``preempted_peer``). Only a peer that behaves as a PX4 keeps the slot against newcomers.
"""

from __future__ import annotations

import gc
import select
import socket
import threading
import time
from typing import Callable

from tiltsil.config import VehicleConfig

from .faults import FaultLog, stderr_log
from .session import LockstepSession, unknown_totals, Outbox, SessionOptions

DEFAULT_PORT = 4560
REFUSE_AFTER_S = 0.5  # a second connection waits this long for the current peer's EOF
IDLE_TIMEOUT_S = 20.0  # PX4 sends HEARTBEAT + SET_MESSAGE_INTERVAL at once on connect
PREEMPT_AFTER_S = 5.0  # a peer without HIL_ACTUATOR_CONTROLS for this long yields to a newcomer


class SitlServer:
    def __init__(
        self,
        cfg: VehicleConfig,
        make_physics: Callable[[int], tuple[object, object]],
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        options: SessionOptions | None = None,
        log: Callable[[str], None] | None = None,
        status_every_s: float = 10.0,
        send_timeout_s: float = 2.0,
        max_peers: int | None = None,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
    ):
        self.cfg = cfg
        self.make_physics = make_physics
        self.host = host
        self.port = port
        self.options = options or SessionOptions()
        self.log = log or stderr_log
        self.faults = FaultLog(self.log)
        self.status_every_s = status_every_s
        self.send_timeout_s = send_timeout_s
        self.max_peers = max_peers
        self.idle_timeout_s = idle_timeout_s
        self.idle_peers = 0
        self._connected_at = 0.0
        self._extra_since: float | None = None
        self.stop_event = threading.Event()
        self.session: LockstepSession | None = None
        self.sessions: list[dict] = []  # status of finished sessions
        self.peers = 0
        self.refused_peers = 0
        self.preempted_peers = 0
        self._live_at = 0.0  # wall time of the current peer's connect / last HIL_ACTUATOR_CONTROLS
        self._acts_seen = 0
        self._listener: socket.socket | None = None
        self._peer: socket.socket | None = None
        self._last_status = time.monotonic()
        self.ready = threading.Event()
        self._reset_wall_stats()

    def _reset_wall_stats(self) -> None:
        # per-step wall time (perf_counter_ns) of the lockstep steps of this session
        self._work_ns = 0  # answer read -> next HIL_SENSOR (+ HIL_STATE_QUATERNION ...) packed
        self._send_ns = 0  # the sendall() of those frames
        self._work_n = 0
        self._first_ns: int | None = None
        self._last_ns: int | None = None

    def _wall_stats(self) -> dict | None:
        if not self._work_n:
            return None
        span = (self._last_ns - self._first_ns) * 1e-9
        return {"work": round(self._work_ns / self._work_n / 1e3, 2), "send": round(self._send_ns / self._work_n / 1e3, 2),
                "steps_per_s": round((self._work_n - 1) / span, 1) if span > 0 else None}

    # ------------------------------------------------------------------ lifecycle
    def bind(self) -> int:
        """Create the listening socket; returns the bound port (useful with port 0)."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(4)
        s.setblocking(False)
        self._listener = s
        self.port = s.getsockname()[1]
        self.log(f"tiltsil bridge: vehicle {self.cfg.name}; waiting for PX4 SITL on tcp://{self.host}:{self.port}")
        self.ready.set()
        return self.port

    def stop(self) -> None:
        self.stop_event.set()

    def serve(self) -> None:
        """Run until :meth:`stop` (or ``max_peers`` sessions have ended)."""
        if self._listener is None:
            self.bind()
        try:
            while not self.stop_event.is_set():
                if self._peer is None:
                    if self.max_peers is not None and self.peers >= self.max_peers:
                        break
                    r, _, _ = select.select([self._listener], [], [], 0.05)
                    if r:
                        try:
                            self._accept()
                        except Exception as e:  # noqa: BLE001
                            self._internal_error(e)
                    continue
                try:
                    self._serve_peer_once()
                except Exception as e:  # noqa: BLE001 - a bug must not take the server down
                    self._internal_error(e)
        finally:
            self._end_session("bridge stopping")
            if self._listener is not None:
                self._listener.close()
                self._listener = None

    # ------------------------------------------------------------------ internals
    def _internal_error(self, e: Exception) -> None:
        import traceback

        self.faults.counts["internal_error"] += 1
        tb = "".join(traceback.format_exception(e)).rstrip()
        self.log(f"tiltsil bridge: internal error, ending this peer's session:\n{tb}")
        self._end_session(f"internal error: {e}")

    def _accept(self) -> None:
        try:
            conn, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self.send_timeout_s)
        self.peers += 1
        self._peer = conn
        physics, sensors = self.make_physics(self.peers - 1)
        self.session = LockstepSession(self.cfg, physics, sensors, self.options, self.faults, self.log)
        # Everything built so far (modules, numba dispatchers, this session's physics) lives for
        # the session: keep it out of the cyclic collector, whose full passes over ~125 000
        # start-up objects took 25-35 ms (more under load) in the middle of a lockstep step.
        gc.collect()
        gc.freeze()
        self._reset_wall_stats()
        self._connected_at = self._live_at = time.monotonic()
        self._acts_seen = 0
        self._extra_since = None
        self.log(f"tiltsil bridge: peer {self.peers} connected from {addr[0]}:{addr[1]} (fresh simulation, sim time 0)")
        self._send(self.session.start(time.monotonic()))

    def _refuse_extra(self) -> None:
        try:
            conn, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        self.refused_peers += 1
        if self.refused_peers == 1:
            self.log(f"tiltsil bridge: refused a second peer from {addr[0]}:{addr[1]} (one PX4 per bridge; use --instance)")
        conn.close()

    def _serve_peer_once(self) -> None:
        sess = self.session
        now = time.monotonic()
        wait = min(0.05, sess.next_wakeup(now))
        if self._extra_since is not None and now - self._extra_since >= REFUSE_AFTER_S:
            self._refuse_extra()  # the current peer is still there: the new one is a second PX4
            self._extra_since = None
        # while a second connection waits in the backlog, the listener is left out of select
        watch = [self._peer] if self._extra_since is not None else [self._peer, self._listener]
        try:
            r, _, _ = select.select(watch, [], [], wait)
        except (OSError, ValueError):
            self._end_session("socket error")
            return
        if self._listener in r:
            if self._preemptable(now):
                self.preempted_peers += 1
                why = ("sent no valid MAVLink" if not sess.received else
                       f"no HIL_ACTUATOR_CONTROLS for {now - self._live_at:.1f} s")
                self.faults.fault("preempted_peer", f"a new connection replaced a peer that {why}")
                self._end_session(f"replaced by a new connection ({why})")
                return
            self._extra_since = now  # decided after the peer's own events (its EOF may be next)
        if self._peer in r:
            t0 = time.perf_counter_ns()
            try:
                data = self._peer.recv(65536)
            except (ConnectionError, OSError):
                data = b""
            if not data:
                self._end_session("peer disconnected")
                return
            answers = sess.answers
            out = sess.receive(data, time.monotonic())
            acts = sess.received.get("HIL_ACTUATOR_CONTROLS", 0)
            if acts != self._acts_seen:
                self._acts_seen = acts
                self._live_at = time.monotonic()
            t1 = time.perf_counter_ns()
            if not self._send(out):
                return
            if sess.answers != answers:
                t2 = time.perf_counter_ns()
                self._work_ns += t1 - t0
                self._send_ns += t2 - t1
                self._work_n += 1
                if self._first_ns is None:
                    self._first_ns = t2
                self._last_ns = t2
        if not self._send(sess.tick(time.monotonic())):
            return
        now = time.monotonic()
        if not sess.received and now - self._connected_at >= self.idle_timeout_s:
            self.idle_peers += 1
            self.faults.fault("idle_peer", f"no valid MAVLink frame within {self.idle_timeout_s:g} s of connecting")
            self._end_session(f"no valid MAVLink within {self.idle_timeout_s:g} s")
            return
        if now - self._last_status >= self.status_every_s:
            self._last_status = now
            st = sess.status()
            self.log(
                f"tiltsil bridge: {st['phase']}, sim t = {st['sim_time_us'] / 1e6:.1f} s, "
                f"{st['steps']} steps, {st['timeouts']} timeouts"
            )
            self.faults.maybe_summarise()

    def _preemptable(self, now: float) -> bool:
        """The current peer is not (or no longer) behaving as a PX4 (module doc)."""
        sess = self.session
        return sess is not None and (not sess.received or now - self._live_at >= PREEMPT_AFTER_S)

    def _send(self, out: Outbox) -> bool:
        if not out.to_peer or self._peer is None:
            return self._peer is not None
        try:
            self._peer.sendall(b"".join(out.to_peer))
            return True
        except (OSError, socket.timeout):
            self._end_session("peer vanished (send failed)")
            return False

    def _end_session(self, why: str) -> None:
        line = None
        if self.session is not None:
            self.session.close()
            st = self.session.status()
            st["peer"] = self.peers
            st["ended"] = why
            st["step_wall_us"] = self._wall_stats()
            self.sessions.append(st)
            line = (f"tiltsil bridge: peer {self.peers}: {why} after {st['steps']} steps "
                    f"(sim t = {st['sim_time_us'] / 1e6:.3f} s, {st['timeouts']} timeouts)")
            self.session = None
        if self._peer is not None:
            try:
                self._peer.close()
            except OSError:
                pass
            self._peer = None
        if line:
            self.log(line)  # after the socket is closed: the line means the session is gone

    def status(self) -> dict:
        sessions = list(self.sessions)
        if self.session is not None:
            cur = self.session.status()
            cur["peer"] = self.peers
            cur["step_wall_us"] = self._wall_stats()
            sessions.append(cur)
        return {
            "mode": "sitl",
            "link": f"tcp://{self.host}:{self.port}",
            "peers": self.peers,
            "refused_peers": self.refused_peers,
            "preempted_peers": self.preempted_peers,
            "idle_peers": self.idle_peers,
            "steps": sum(s["steps"] for s in sessions),
            "timeouts": sum(s["timeouts"] for s in sessions),
            "faults": self.faults.as_dict(),
            "unknown_ids": unknown_totals(sessions),
            "gcs_unknown_ids": unknown_totals(sessions, "gcs_unknown_ids"),
            "sim_time_us": sessions[-1]["sim_time_us"] if sessions else 0,
            "sessions": sessions,
        }
