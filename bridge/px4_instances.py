"""PX4 SITL instance numbers: which are taken on this machine, and what instance N uses.

PX4's POSIX ``main.cpp`` keeps, per instance N, a lock file ``/tmp/px4_lock-N`` (an fcntl write
lock held for the life of the server, *set_server_running*) and a UNIX command socket
``/tmp/px4-sock-N``. The paths are hard-coded (not ``$TMPDIR``) and shared by every network
namespace of a machine that shares ``/tmp``: two PX4s of one instance number collide even when
their ports cannot. So:

* :func:`lock_holder` asks the kernel (``F_GETLK``) who holds instance N's lock: a pid, or None
  (no file, or a file left by a killed PX4 -- a stale file is free);
* :func:`claim` picks the first free instance (or checks the one asked for) under tiltsil's own
  selection lock (``flock`` on ``/tmp/tiltsil-px4-instances.lock``), which the caller holds until
  its PX4 holds the PX4 lock (:meth:`Claim.wait_held`), so two tiltsils starting at once never
  pick the same number;
* :class:`Endpoints` are the ports of instance N as PX4's ``px4-rc.mavlink`` sets them.
"""

from __future__ import annotations

import fcntl
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tiltsil.errors import TiltsilError

LOCK_DIR = Path("/tmp")  # PX4 hard-codes /tmp (platforms/posix/src/px4/common/main.cpp)
SELECT_LOCK = LOCK_DIR / "tiltsil-px4-instances.lock"
MAX_INSTANCE = 255

SIM_PORT_BASE = 4560
API_PORT_BASE = 14540
GCS_PORT = 14550
API_LOCAL_PORT_BASE = 14580
GCS_LOCAL_PORT_BASE = 18570
PAYLOAD_LOCAL_BASE, PAYLOAD_REMOTE_BASE = 14280, 14030
GIMBAL_LOCAL_BASE, GIMBAL_REMOTE_BASE = 13030, 13280

_FLOCK = "hhqqi"  # struct flock on Linux (l_type, l_whence, l_start, l_len, l_pid)


def lock_path(n: int) -> Path:
    return LOCK_DIR / f"px4_lock-{n}"


def sock_path(n: int) -> Path:
    return LOCK_DIR / f"px4-sock-{n}"


def lock_holder(n: int) -> int | None:
    """The pid holding PX4 instance ``n``'s lock, or None when it is free."""
    try:
        fd = os.open(lock_path(n), os.O_RDONLY)
    except OSError:
        return None
    try:
        raw = fcntl.fcntl(fd, fcntl.F_GETLK, struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0))
    except OSError:
        return None
    finally:
        os.close(fd)
    l_type, _, _, _, pid = struct.unpack(_FLOCK, raw)
    return None if l_type == fcntl.F_UNLCK else int(pid) or -1


def _describe(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        cmd = ""
    return f"pid {pid}" + (f" ({cmd[:80]})" if cmd else "")


class Claim:
    """An instance number picked under the selection lock; :meth:`release` (or
    :meth:`wait_held` succeeding) lets the next tiltsil pick."""

    def __init__(self, instance: int, fd: int | None):
        self.instance = instance
        self._fd = fd

    def wait_held(self, pid: int, alive, timeout_s: float = 10.0) -> bool:
        """Until PX4 (``pid``) holds its instance lock (True), or ``alive()`` turns False or
        ``timeout_s`` passes (False); the selection lock is released either way."""
        end = time.monotonic() + timeout_s
        ev = threading.Event()
        try:
            while True:
                if lock_holder(self.instance) == pid:
                    return True
                if not alive() or time.monotonic() > end:
                    return False
                ev.wait(0.01)  # a kernel lock has no notification: look again shortly
        finally:
            self.release()

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None


def ensure_free(instance: int) -> None:
    """A one-line :class:`TiltsilError` naming the holder's pid when ``instance`` is taken."""
    pid = lock_holder(instance)
    if pid is not None:
        raise TiltsilError(f"-i {instance}: PX4 instance {instance} is taken: {lock_path(instance)} is held by "
                           f"{_describe(pid)}; omit -i to take the first free instance")


def claim(instance: int | None, *, timeout_s: float = 30.0) -> Claim:
    """Instance ``instance`` if it is free (else a one-line :class:`TiltsilError` naming the
    holder's pid), or the first free one when ``instance`` is None."""
    if instance is not None and not 0 <= instance <= MAX_INSTANCE:
        raise TiltsilError(f"-i {instance}: the PX4 instance must be in 0..{MAX_INSTANCE}")
    fd = None
    try:
        fd = os.open(SELECT_LOCK, os.O_RDWR | os.O_CREAT, 0o666)
        end = time.monotonic() + timeout_s
        ev = threading.Event()
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    raise TiltsilError(f"{SELECT_LOCK} held by another tiltsil for {timeout_s:g} s; "
                                       "is one stuck starting PX4?") from None
                ev.wait(0.02)
    except OSError:
        fd = None  # no writable /tmp: pick without the selection lock (PX4 itself will say "already running")
    try:
        if instance is not None:
            ensure_free(instance)
            return Claim(instance, fd)
        for n in range(MAX_INSTANCE + 1):
            if lock_holder(n) is None:
                return Claim(n, fd)
        raise TiltsilError(f"no free PX4 instance: /tmp/px4_lock-0..{MAX_INSTANCE} are all held")
    except BaseException:
        if fd is not None:
            os.close(fd)
        raise


@dataclass(frozen=True)
class Endpoints:
    """Where instance N is reachable (all on 127.0.0.1), as ``px4-rc.mavlink`` of PX4 v1.15 sets
    them: the GCS link from local UDP 18570+N to 14550, the API/offboard link from 14580+N to
    14540+N (14549 for N > 9), the payload link 14280+N -> 14030+N, the gimbal link
    13030+N -> 13280+N; the simulator TCP 4560+N (the bridge listens)."""

    instance: int

    @property
    def sim_port(self) -> int:
        return SIM_PORT_BASE + self.instance

    @property
    def api_port(self) -> int:
        return API_PORT_BASE + self.instance if self.instance <= 9 else API_PORT_BASE + 9

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://0.0.0.0:{self.api_port}"

    @property
    def sysid(self) -> int:
        return self.instance + 1

    def to_dict(self) -> dict:
        n = self.instance
        return {
            "instance": n,
            "sysid": self.sysid,
            "simulator": f"tcp://127.0.0.1:{self.sim_port}",
            "mavsdk": self.mavsdk_url,
            "api_udp_port": self.api_port,
            "gcs_udp_port": GCS_PORT,
            "px4_local_udp_ports": [API_LOCAL_PORT_BASE + n, GCS_LOCAL_PORT_BASE + n],
            "udp_links": {
                "gcs": {"local": GCS_LOCAL_PORT_BASE + n, "remote": GCS_PORT},
                "api": {"local": API_LOCAL_PORT_BASE + n, "remote": self.api_port},
                "payload": {"local": PAYLOAD_LOCAL_BASE + n, "remote": PAYLOAD_REMOTE_BASE + n},
                "gimbal": {"local": GIMBAL_LOCAL_BASE + n, "remote": GIMBAL_REMOTE_BASE + n},
            },
            "lock_file": str(lock_path(n)),
            "socket_file": str(sock_path(n)),
        }


__all__ = ["Claim", "Endpoints", "claim", "ensure_free", "lock_holder", "lock_path", "sock_path"]
