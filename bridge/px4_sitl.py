"""Real PX4 SITL behind ``tiltsil bridge``, as one managed pair of processes (``tiltsil sitl``).

What :class:`Px4Sitl` does, in order:

1. **A private working copy** of the PX4 build (:func:`resolve_build`: a folder with ``bin/px4``
   and ``etc/``, i.e. ``build/px4_sitl_default`` of a PX4-Autopilot checkout or a folder laid
   out like it; a checkout root is accepted too). ``bin/px4`` and ``etc/`` are copied into a
   fresh temporary directory, the run directory (~4 MB), with the ``px4-<module>`` command
   links made there. The user's build is only read.
2. **The vehicle's airframe** (:mod:`bridge.airframe`) goes into the copy's
   ``etc/init.d-posix/airframes/``: the shipped file when the config is a shipped one and the
   file has the parameters it would be generated with, else generated for the config, under an autostart id that
   no other airframe in the copy uses (rcS picks the airframe by the id's prefix, so two files
   with one id would be ambiguous). PX4 is started with ``PX4_SYS_AUTOSTART=<id>``.
3. **An instance number** (:mod:`bridge.px4_instances`): the one asked for if its
   ``/tmp/px4_lock-N`` is free (else a one-line error naming the holder's pid), or the first free
   one; held under tiltsil's selection lock until PX4 holds its own lock.
4. **The bridge** (``python -m tiltsil bridge --instance N``; TCP 127.0.0.1:4560+N) first, then
   **PX4 instance N** with every path given: ``px4 -d -i N -w <run>/rootfs <run>/px4/etc``
   (PX4 v1.15 ``platforms/posix/src/px4/common/main.cpp``: the positional argument is the data
   directory, linked as ``./etc`` into the working directory ``-w``). Without them PX4 falls back
   to its compile-time ``PX4_BINARY_DIR/rootfs/N`` whenever that tree exists -- a user's own
   build -- and writes its parameters, dataman and ULogs there. So everything PX4 writes
   (``parameters.bson``, ``dataman``, ``eeprom/``, ``log/``) lands in the run directory, which
   nothing else uses: fresh parameters every start. PX4 runs in its own process group, with
   ``PX4_SIM_SPEED_FACTOR`` = the bridge's speed factor, and serves MAVLink as its
   ``px4-rc.mavlink`` says (:class:`~bridge.px4_instances.Endpoints`).
5. **Stop**: SIGTERM to PX4's process group (it prints ``PX4 Exiting...``), then the bridge
   (it ends with its single peer; SIGTERM if it does not). PX4's console (``px4-console.log``),
   the bridge's stderr (``bridge.log``) and every ULog PX4 wrote (``log/**/*.ulg`` in the
   working directory) are kept in ``out_dir``; the run directory is removed.

**HITL** (``hitl=True``, ``tiltsil sitl --hitl``): the Pixhawk session rehearsed on the host.
PX4's non-lockstep build (``bin-nolockstep/px4`` of the build folder, or a ``px4_sitl_nolockstep``
build given as the build) runs tiltsil's HITL start-up (``bridge/px4/rcS-hitl``: ``SYS_HITL 1``,
``sensors -h``, ``commander -h``, ``pwm_out_sim -m hil``, ``mavlink`` on a serial device) with the
vehicle's airframe; its serial device is one end of a :class:`~bridge.null_modem.NullModem`, and
``tiltsil bridge --link serial://<other end>:921600`` -- the same serial code path as with a
board -- forwards MAVLink to UDP 14540+N (MAVSDK) and 14550 (QGC).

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
from .px4_instances import Endpoints, claim, ensure_free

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

    def hitl_binary(self) -> Path:
        """PX4's non-lockstep POSIX binary for HITL: ``bin-nolockstep/px4`` in the build folder,
        ``../px4_sitl_nolockstep/bin/px4`` beside it, or ``bin/px4`` itself when it is one. The
        lockstep build's clock stands still without a simulator module (reference §7), so it is
        refused with that reason."""
        cands = (self.root / "bin-nolockstep" / "px4", self.root.parent / "px4_sitl_nolockstep" / "bin" / "px4", self.binary)
        for c in cands:
            if c.is_file() and not is_lockstep(c):
                return c
        raise TiltsilError(f"--hitl: no non-lockstep PX4 in {self.root} (tried {', '.join(str(c) for c in cands[:2])}; "
                           f"{self.binary} is a lockstep build, whose clock stands still in HITL): "
                           "build px4_sitl_nolockstep (make px4_sitl_nolockstep)")


def is_lockstep(binary: Path) -> bool:
    """Whether a PX4 POSIX binary has the lockstep scheduler (px4_sitl_default) -- its symbol
    names are in the binary even when it is stripped (px4_sitl_nolockstep has none)."""
    return b"px4_lockstep_register_component" in Path(binary).read_bytes()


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
    instance: int = -1
    hitl: bool = False
    px4_binary: str = ""
    #: the private run directory (removed at stop) and what PX4 wrote in its working directory
    run_dir: str = ""
    run_files: list = field(default_factory=list)
    null_modem: dict | None = None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class Px4Sitl:
    """One PX4 SITL instance and its bridge. ``start()`` ... ``stop()`` (or a ``with`` block).
    ``instance=None`` takes the first free instance; ``hitl=True`` runs PX4's HITL path over a
    null-modem (module docstring)."""

    def __init__(self, build: Px4Build, cfg: VehicleConfig, *, instance: int | None = 0, speed_factor: float = 1.0,
                 out_dir: str | Path | None = None, seed: int = 0, lockstep_timeout_ms: float = 2000.0,
                 extra_env: dict | None = None, params: dict | None = None, log=None, hitl: bool = False,
                 baud: int = 921600):
        if instance is not None and instance < 0:
            raise TiltsilError(f"-i {instance}: the instance must be >= 0")
        if not speed_factor > 0:
            raise TiltsilError(f"--speed-factor {speed_factor}: must be > 0 (PX4_SIM_SPEED_FACTOR)")
        if hitl and speed_factor != 1.0:
            raise TiltsilError(f"--hitl --speed-factor {speed_factor:g}: HITL runs in real time (PX4's clock is the host's)")
        self.build, self.cfg = build, cfg
        self.hitl, self.baud = hitl, int(baud)
        self.px4_binary = build.hitl_binary() if hitl else build.binary
        self.requested_instance = instance
        self.instance = instance if instance is not None else -1  # known once start() has claimed one
        self.speed_factor = float(speed_factor)
        self.endpoints = Endpoints(max(self.instance, 0))
        self._out_dir = Path(out_dir) if out_dir else None
        self.out_dir = self._out_dir or Path("tiltsil-runs") / f"sitl-{instance if instance is not None else 'auto'}"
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
        self.modem = None
        self._bridge_log: _LineLog | None = None
        self._px4_log: _LineLog | None = None
        self.autostart = 0
        self.airframe: Path | None = None
        self._stopped = False
        self._status: SitlStatus | None = None

    # ---------------------------------------------------------------- set-up
    @property
    def rootfs(self) -> Path:
        """PX4's working directory (``-w``): parameters, dataman, eeprom/, log/ go here."""
        return self.tmp / "rootfs"

    def prepare(self) -> Path:
        """The run directory: the private copy (``px4/bin``, ``px4/etc`` with the vehicle's
        airframe); PX4 makes the working directory (``rootfs``) itself. Returns the run directory."""
        self.tmp = Path(tempfile.mkdtemp(prefix="tiltsil-px4-"))
        px4 = self.tmp / "px4"
        (px4 / "bin").mkdir(parents=True)
        shutil.copy2(self.px4_binary, px4 / "bin" / "px4")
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
        if self.hitl:
            from tiltsil.resources import _package_dir

            shutil.copyfile(_package_dir("tiltsil.bridge") / "px4" / "rcS-hitl", px4 / "rcS-hitl")
        return self.tmp

    def px4_command(self) -> list[str]:
        """PX4's command line: daemon, instance, working directory and data directory given."""
        px4 = self.tmp / "px4"
        cmd = [str(px4 / "bin" / "px4"), "-d", "-i", str(self.instance), "-w", str(self.rootfs)]
        if self.hitl:
            cmd += ["-s", str(px4 / "rcS-hitl")]
        return cmd + [str(px4 / "etc")]

    def _bridge_command(self) -> list[str]:
        src = Path(str(self.cfg.source))
        cmd = [sys.executable, "-m", "tiltsil", "bridge", "--config", str(src.resolve()) if src.is_file() else str(src),
               "--seed", str(self.seed), "--json"]
        if self.hitl:
            return cmd + ["--link", f"serial://{self.modem.b}:{self.baud}", "--api-port", str(self.endpoints.api_port),
                          "--gcs-port", str(self.endpoints.to_dict()["gcs_udp_port"])]
        return cmd + ["--instance", str(self.instance), "--speed-factor", f"{self.speed_factor:g}", "--max-peers", "1",
                      "--lockstep-timeout-ms", f"{self.lockstep_timeout_ms:g}"]

    def start(self, ready_timeout_s: float = 60.0) -> "Px4Sitl":
        """Bridge, then PX4; returns once PX4 has connected to the bridge (its console says
        ``Simulator connected``; HITL: the bridge says the board answered). A one-line
        :class:`TiltsilError` with the console's tail if either fails to come up."""
        if self.requested_instance is not None:
            ensure_free(self.requested_instance)  # taken: fail at once, before copying
        self.prepare()
        picked = claim(self.requested_instance)
        try:
            self.instance = picked.instance
            self.endpoints = Endpoints(self.instance)
            if self._out_dir is None:
                self.out_dir = Path("tiltsil-runs") / f"sitl-{self.instance}"
            self.out_dir.mkdir(parents=True, exist_ok=True)
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            if self.hitl:
                from .null_modem import NullModem

                self.modem = NullModem().start()
            self.bridge = subprocess.Popen(self._bridge_command(), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           stdin=subprocess.DEVNULL, start_new_session=True)
            self._bridge_log = _LineLog(self.bridge.stderr, self.out_dir / "bridge.log", "bridge-log")
            up = "HITL on" if self.hitl else "waiting for PX4 SITL"
            if self._bridge_log.wait_for(up, ready_timeout_s) is None:
                tail = self._bridge_log.tail(5)
                self.stop()
                where = f"serial://{self.modem.b}" if self.hitl else f"tcp://127.0.0.1:{self.endpoints.sim_port}"
                raise TiltsilError(f"tiltsil bridge did not start on {where}: {tail or 'no output'}")
            penv = dict(env, PATH=f"{self.tmp / 'px4' / 'bin'}{os.pathsep}{env.get('PATH', '')}", PX4_SYS_AUTOSTART=str(self.autostart),
                        PX4_SIM_MODEL=model_name(self.cfg), PX4_SIM_HOST_ADDR="127.0.0.1", PX4_SIM_SPEED_FACTOR=f"{self.speed_factor:g}")
            if self.hitl:
                penv.update(PX4_HITL_DEVICE=self.modem.a, PX4_HITL_BAUD=str(self.baud), PX4_HITL_AIRFRAME=self.airframe.name,
                            PX4_HITL_SYS_ID="1")
            penv.update(self.extra_env)
            self.px4 = subprocess.Popen(self.px4_command(), cwd=self.tmp, env=penv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
            self._px4_log = _LineLog(self.px4.stdout, self.out_dir / "px4-console.log", "px4-console")
            held = picked.wait_held(self.px4.pid, lambda: self.px4.poll() is None)
        finally:
            picked.release()
        if not held:
            tail = self._px4_log.tail(4).replace("\n", " | ")
            self.stop()
            raise TiltsilError(f"PX4 did not take instance {self.instance} ({tail})")
        if self.hitl:
            ok = self._bridge_log.wait_for("board answered", ready_timeout_s)
            what = "answer the bridge on the null-modem"
        else:
            ok = self._px4_log.wait_for("Simulator connected", ready_timeout_s)
            what = "connect to the bridge"
        if ok is None:
            tail = self._px4_log.tail(8).replace("\n", " | ")
            self.stop()
            raise TiltsilError(f"PX4 (instance {self.instance}) did not {what} within {ready_timeout_s:g} s: {tail}")
        self.log(f"PX4 {'HITL' if self.hitl else 'SITL'} instance {self.instance} up (airframe {self.airframe.name}"
                 + (f", {self.px4_binary.parent.name}/px4 on {self.modem.a} <-> bridge on {self.modem.b} @ {self.baud}"
                    if self.hitl else f", speed factor {self.speed_factor:g}") + ")")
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
            if self.hitl and self.bridge.poll() is None:
                self.bridge.send_signal(signal.SIGTERM)  # a serial bridge serves until told to stop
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
        modem = None
        if self.modem is not None:
            modem = self.modem.status()
            self.modem.close()
        ulogs, run_files = [], []
        if self.tmp is not None and not self._stopped:
            if self.rootfs.is_dir():
                run_files = sorted(str(f.relative_to(self.rootfs)) for f in self.rootfs.rglob("*")
                                   if f.is_file() and not f.relative_to(self.rootfs).parts[0] == "etc")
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
            instance=self.instance, hitl=self.hitl, px4_binary=str(self.px4_binary),
            run_dir=str(self.tmp) if self.tmp else "", run_files=run_files, null_modem=modem,
        )
        return self._status


__all__ = ["Px4Build", "Px4Sitl", "Endpoints", "resolve_build", "find_build", "install_airframe", "ENV_VAR"]
