"""Real PX4 SITL behind ``tiltsil bridge``, as one managed pair of processes (``tiltsil sitl``).

What :class:`Px4Sitl` does, in order:

1. **A private working copy** of the PX4 build (:func:`resolve_build`: a folder with ``bin/px4``
   and ``etc/``, i.e. ``build/px4_sitl_default`` of a PX4-Autopilot checkout or a folder laid
   out like it; a checkout root is accepted too). ``bin/px4`` and ``etc/`` are copied into a
   fresh temporary directory (~4 MB); PX4 makes its own ``px4-<module>`` command links there on
   start. The user's build is only read.
2. **The vehicle's airframe** (:mod:`bridge.airframe`) goes into the copy's
   ``etc/init.d-posix/airframes/``: the shipped file when the config is a shipped one and the
   file has the parameters it would be generated with, else generated for the config, under an autostart id that
   no other airframe in the copy uses (rcS picks the airframe by the id's prefix, so two files
   with one id would be ambiguous). PX4 is started with ``PX4_SYS_AUTOSTART=<id>``.
3. **A fresh working directory** (``rootfs`` with an ``etc`` link): no ``parameters.bson`` or
   ``dataman`` from an earlier run, so the airframe's defaults apply.
4. **The bridge** (``python -m tiltsil bridge --instance N``; TCP 127.0.0.1:4560+N) first, then
   **PX4 instance N** (``px4 -i N -d``) in its own process group, with
   ``PX4_SIM_SPEED_FACTOR`` = the bridge's speed factor. PX4 then serves MAVLink as its
   ``px4-rc.mavlink`` says: the API/offboard link sends to UDP 14540+N (``udpin://0.0.0.0:14540+N``
   for MAVSDK), the GCS link to UDP 14550 (every instance), from local ports 14580+N / 18570+N.
5. **Stop**: SIGTERM to PX4's process group (it prints ``PX4 Exiting...``), then the bridge
   (it ends with its single peer; SIGTERM if it does not). PX4's console (``px4-console.log``),
   the bridge's stderr (``bridge.log``) and every ULog PX4 wrote (``log/**/*.ulg`` in the
   working directory) are kept in ``out_dir``; the temporary copy is removed.

Waiting is on observable conditions only (a line printed, a process exiting), each with a
wall-clock timeout; nothing here sleeps to synchronise.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tiltsil.config import VehicleConfig
from tiltsil.errors import TiltsilError

from .airframe import airframe_filename, autostart_for, model_name, parse_airframe, sitl_airframe

SIM_PORT_BASE = 4560
API_PORT_BASE = 14540
GCS_PORT = 14550
API_LOCAL_PORT_BASE = 14580
GCS_LOCAL_PORT_BASE = 18570
#: autostart ids tried for a config without a shipped airframe (the 22100.. block is tiltsil's)
USER_AUTOSTART_FIRST = 22190
ENV_VAR = "TILTSIL_PX4"


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build: ``root/bin/px4`` and ``root/etc/init.d-posix/rcS``."""

    root: Path

    @property
    def binary(self) -> Path:
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        return self.root / "etc"


def resolve_build(path: str | os.PathLike | None) -> Px4Build:
    """The PX4 build at ``path`` (or ``$TILTSIL_PX4`` when ``path`` is None); a one-line
    :class:`TiltsilError` naming the path when it is not one."""
    if path is None or str(path) == "":
        path = os.environ.get(ENV_VAR)
        if not path:
            raise TiltsilError(f"no PX4 build given: pass --px4 PATH or set {ENV_VAR} (a folder with bin/px4 and etc/)")
    p = Path(path).expanduser()
    for cand in (p, p / "build" / "px4_sitl_default"):
        if (cand / "bin" / "px4").is_file() and (cand / "etc" / "init.d-posix" / "rcS").is_file():
            return Px4Build(cand.resolve())
    raise TiltsilError(f"--px4 {str(path)!r}: not a PX4 SITL build (expected bin/px4 and etc/init.d-posix/rcS in it "
                       "or in build/px4_sitl_default/)")


def find_build(explicit: str | os.PathLike | None = None, search: tuple = ()) -> Px4Build | None:
    """``explicit``, else ``$TILTSIL_PX4``, else the first of ``search`` that is a build; None if
    none is (for callers that skip, such as tests)."""
    for cand in (explicit, os.environ.get(ENV_VAR), *search):
        if cand:
            try:
                return resolve_build(cand)
            except TiltsilError:
                if cand is explicit:
                    raise
    return None


@dataclass(frozen=True)
class Endpoints:
    """Where instance N is reachable (all on 127.0.0.1)."""

    instance: int

    @property
    def sim_port(self) -> int:
        return SIM_PORT_BASE + self.instance

    @property
    def api_port(self) -> int:
        return API_PORT_BASE + self.instance

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://0.0.0.0:{self.api_port}"

    @property
    def sysid(self) -> int:
        return self.instance + 1

    def to_dict(self) -> dict:
        return {
            "instance": self.instance,
            "sysid": self.sysid,
            "simulator": f"tcp://127.0.0.1:{self.sim_port}",
            "mavsdk": self.mavsdk_url,
            "api_udp_port": self.api_port,
            "gcs_udp_port": GCS_PORT,
            "px4_local_udp_ports": [API_LOCAL_PORT_BASE + self.instance, GCS_LOCAL_PORT_BASE + self.instance],
        }


def install_airframe(cfg: VehicleConfig, airframes_dir: Path) -> tuple[int, Path]:
    """Write ``cfg``'s SITL airframe into ``airframes_dir`` (a private copy); returns (autostart
    id, file). Uses the shipped file when its parameters are the config's generated ones."""
    from tiltsil.resources import shipped_airframes_dir

    text = sitl_airframe(cfg)
    name = model_name(cfg)
    for old in airframes_dir.glob(f"*_{name}"):
        old.unlink()  # an earlier install of this name in the user's build: ours replaces it
    used = {f.name.split("_", 1)[0] for f in airframes_dir.iterdir()}
    shipped = Path(shipped_airframes_dir()) / airframe_filename(cfg, "sitl")
    autostart = autostart_for(cfg)
    if shipped.is_file() and parse_airframe(shipped.read_text(encoding="utf-8")) == parse_airframe(text) and str(autostart) not in used:
        dest = airframes_dir / shipped.name
        shutil.copyfile(shipped, dest)
    else:
        autostart = USER_AUTOSTART_FIRST
        while str(autostart) in used:
            autostart += 1
        dest = airframes_dir / airframe_filename(cfg, "sitl", autostart)
        dest.write_text(text, encoding="utf-8")
    dest.chmod(0o755)
    return autostart, dest


class _LineLog(threading.Thread):
    """Copies a child's output to a file, line by line, and lets callers wait for a line."""

    def __init__(self, stream, path: Path, name: str):
        super().__init__(name=name, daemon=True)
        self.stream = stream
        self.f = open(path, "w", encoding="utf-8", errors="replace")
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.closed = False
        self.start()

    def run(self) -> None:
        try:
            for raw in iter(self.stream.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip("\n")
                self.f.write(line + "\n")
                self.f.flush()
                with self.cond:
                    self.lines.append(line)
                    self.cond.notify_all()
        finally:
            self.f.close()
            with self.cond:
                self.closed = True
                self.cond.notify_all()

    def wait_for(self, needle: str, timeout_s: float) -> str | None:
        """The first line containing ``needle`` (None after ``timeout_s`` or at end of output)."""
        end = time.monotonic() + timeout_s
        i = 0
        with self.cond:
            while True:
                for line in self.lines[i:]:
                    if needle in line:
                        return line
                i = len(self.lines)
                left = end - time.monotonic()
                if self.closed or left <= 0:
                    return None
                self.cond.wait(left)

    def tail(self, n: int = 15) -> str:
        with self.cond:
            return "\n".join(self.lines[-n:])


@dataclass
class SitlStatus:
    endpoints: dict
    out_dir: str
    console: str
    bridge_log: str
    ulogs: list = field(default_factory=list)
    px4_exit: int | None = None
    bridge: dict = field(default_factory=dict)
    airframe: str = ""
    autostart: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class Px4Sitl:
    """One PX4 SITL instance and its bridge. ``start()`` ... ``stop()`` (or a ``with`` block)."""

    def __init__(self, build: Px4Build, cfg: VehicleConfig, *, instance: int = 0, speed_factor: float = 1.0,
                 out_dir: str | Path | None = None, seed: int = 0, lockstep_timeout_ms: float = 2000.0,
                 extra_env: dict | None = None, params: dict | None = None, log=None):
        if instance < 0:
            raise TiltsilError(f"-i {instance}: the instance must be >= 0")
        if not speed_factor > 0:
            raise TiltsilError(f"--speed-factor {speed_factor}: must be > 0 (PX4_SIM_SPEED_FACTOR)")
        self.build, self.cfg = build, cfg
        self.instance, self.speed_factor = instance, float(speed_factor)
        self.endpoints = Endpoints(instance)
        self.out_dir = Path(out_dir) if out_dir else Path("tiltsil-runs") / f"sitl-{instance}"
        self.seed = seed
        self.lockstep_timeout_ms = lockstep_timeout_ms
        self.extra_env = dict(extra_env or {})
        #: PX4 parameters set after the airframe's defaults (``param set NAME VALUE`` appended to the
        #: private copy of the airframe; fresh parameters each start)
        self.params = dict(params or {})
        for k in self.params:
            if not k.replace("_", "").isalnum() or not k.isupper() or len(k) > 16:
                raise TiltsilError(f"--param {k!r}: not a PX4 parameter name (A-Z, 0-9, _; at most 16 characters)")
        self.log = log or (lambda s: None)
        self.tmp: Path | None = None
        self.bridge: subprocess.Popen | None = None
        self.px4: subprocess.Popen | None = None
        self._bridge_log: _LineLog | None = None
        self._px4_log: _LineLog | None = None
        self.autostart = 0
        self.airframe: Path | None = None
        self._stopped = False
        self._status: SitlStatus | None = None

    # ---------------------------------------------------------------- set-up
    def prepare(self) -> Path:
        """The private copy and the fresh working directory; returns the working directory."""
        self.tmp = Path(tempfile.mkdtemp(prefix=f"tiltsil-px4-{self.instance}-"))
        px4 = self.tmp / "px4"
        (px4 / "bin").mkdir(parents=True)
        shutil.copy2(self.build.binary, px4 / "bin" / "px4")
        for f in self.build.binary.parent.iterdir():
            # PX4's module commands are links to px4 (recreated as such: a copied tree may hold
            # them as small files); px4-alias.sh (the rcS aliases) is copied
            if f.name.startswith("px4-") and f.name != "px4-alias.sh":
                (px4 / "bin" / f.name).symlink_to("px4")
            elif f.name == "px4-alias.sh":
                shutil.copy2(f, px4 / "bin" / f.name)
        shutil.copytree(self.build.etc, px4 / "etc", symlinks=True)
        for d, _, files in os.walk(px4):
            os.chmod(d, 0o755)
            for f in files:
                fp = Path(d) / f
                if not fp.is_symlink():
                    fp.chmod(fp.stat().st_mode | 0o600)
        (px4 / "bin" / "px4").chmod(0o755)
        self.autostart, self.airframe = install_airframe(self.cfg, px4 / "etc" / "init.d-posix" / "airframes")
        if self.params:
            with open(self.airframe, "a", encoding="utf-8") as f:
                f.write("\n# tiltsil sitl --param\n" + "".join(f"param set {k} {v}\n" for k, v in self.params.items()))
        rootfs = self.tmp / "rootfs"
        rootfs.mkdir()
        (rootfs / "etc").symlink_to(Path("..") / "px4" / "etc")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        return rootfs

    def start(self, ready_timeout_s: float = 60.0) -> "Px4Sitl":
        """Bridge, then PX4; returns once PX4 has connected to the bridge (its console says
        ``Simulator connected``). A one-line :class:`TiltsilError` with the console's tail if
        either fails to come up."""
        rootfs = self.prepare()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        src = Path(str(self.cfg.source))
        cmd = [sys.executable, "-m", "tiltsil", "bridge", "--config", str(src.resolve()) if src.is_file() else str(src), "--instance", str(self.instance),
               "--speed-factor", f"{self.speed_factor:g}", "--max-peers", "1", "--seed", str(self.seed),
               "--lockstep-timeout-ms", f"{self.lockstep_timeout_ms:g}", "--json",
               "--record-sensors", str(self.out_dir / "sensors.tlog")]  # what PX4 was sent (replay --estimate; ekf15)
        self.bridge = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                       start_new_session=True)
        self._bridge_log = _LineLog(self.bridge.stderr, self.out_dir / "bridge.log", "bridge-log")
        if self._bridge_log.wait_for("waiting for PX4 SITL", ready_timeout_s) is None:
            tail = self._bridge_log.tail(5)
            self.stop()
            raise TiltsilError(f"tiltsil bridge did not start on tcp://127.0.0.1:{self.endpoints.sim_port}: {tail or 'no output'}")
        penv = dict(env, PATH=f"{self.tmp / 'px4' / 'bin'}{os.pathsep}{env.get('PATH', '')}", PX4_SYS_AUTOSTART=str(self.autostart), PX4_SIM_MODEL=model_name(self.cfg), PX4_SIM_HOST_ADDR="127.0.0.1",
                    PX4_SIM_SPEED_FACTOR=f"{self.speed_factor:g}", **self.extra_env)
        self.px4 = subprocess.Popen([str(self.tmp / "px4" / "bin" / "px4"), "-i", str(self.instance), "-d"], cwd=rootfs, env=penv,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self._px4_log = _LineLog(self.px4.stdout, self.out_dir / "px4-console.log", "px4-console")
        if self._px4_log.wait_for("Simulator connected", ready_timeout_s) is None:
            tail = self._px4_log.tail(8).replace("\n", " | ")
            self.stop()
            raise TiltsilError(f"PX4 SITL (instance {self.instance}) did not connect to the bridge within {ready_timeout_s:g} s: {tail}")
        self.log(f"PX4 SITL instance {self.instance} up (airframe {self.airframe.name}, speed factor {self.speed_factor:g})")
        return self

    def __enter__(self) -> "Px4Sitl":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def console_lines(self) -> list[str]:
        return list(self._px4_log.lines) if self._px4_log else []

    def alive(self) -> bool:
        return self.px4 is not None and self.px4.poll() is None

    # ---------------------------------------------------------------- stop
    def kill_px4(self) -> None:
        """SIGKILL PX4's process group (fault injection: the autopilot dies mid-flight)."""
        if self.px4 is not None and self.px4.poll() is None:
            os.killpg(self.px4.pid, signal.SIGKILL)

    def stop(self, timeout_s: float = 20.0) -> SitlStatus:
        """SIGTERM to PX4's process group, then the bridge; keep the console and ULogs. A second
        call returns the first call's status."""
        import json

        if self._stopped:
            return self._status

        px4_exit = None
        if self.px4 is not None:
            if self.px4.poll() is None:
                try:
                    os.killpg(self.px4.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
            try:
                px4_exit = self.px4.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.px4.pid, signal.SIGKILL)
                px4_exit = self.px4.wait()
            if self._px4_log is not None:
                self._px4_log.join(5)
        bridge_status: dict = {}
        if self.bridge is not None:
            try:
                out, _ = self.bridge.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                if self.bridge.poll() is None:
                    self.bridge.send_signal(signal.SIGTERM)
                try:
                    out, _ = self.bridge.communicate(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    self.bridge.kill()
                    out, _ = self.bridge.communicate()
            try:
                bridge_status = json.loads(out.decode().strip().splitlines()[-1]) if out and out.strip() else {}
            except (ValueError, IndexError):
                bridge_status = {}
            if self._bridge_log is not None:
                self._bridge_log.join(5)
        ulogs = []
        if self.tmp is not None and not self._stopped:
            logdir = self.tmp / "rootfs" / "log"
            if logdir.is_dir():
                for f in sorted(logdir.rglob("*.ulg")):
                    dest = self.out_dir / "ulog" / f.relative_to(logdir)
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(f, dest)
                    ulogs.append(str(dest))
            shutil.rmtree(self.tmp, ignore_errors=True)
        self._stopped = True
        self._status = SitlStatus(
            endpoints=self.endpoints.to_dict(), out_dir=str(self.out_dir), console=str(self.out_dir / "px4-console.log"),
            bridge_log=str(self.out_dir / "bridge.log"), ulogs=ulogs, px4_exit=px4_exit, bridge=bridge_status,
            airframe=self.airframe.name if self.airframe else "", autostart=self.autostart,
        )
        return self._status


__all__ = ["Px4Build", "Px4Sitl", "Endpoints", "resolve_build", "find_build", "install_airframe", "ENV_VAR"]
