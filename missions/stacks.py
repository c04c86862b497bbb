"""The helper processes ``tiltsil mission run`` starts and stops: ``tiltsil bridge`` + ``tiltsil
autopilot`` on free loopback ports (:class:`LocalStack`), real PX4 SITL behind the bridge
(:class:`SitlHelper`), and which backend a ``--connect`` URL names.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path


from tiltsil.errors import TiltsilError



def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class LocalStack:
    """``tiltsil bridge`` + ``tiltsil autopilot`` as subprocesses on free loopback ports.

    Both run in their own sessions, so a terminal's Ctrl-C reaches only the runner (which then
    lands the vehicle before it stops them). The bridge's lockstep bound is 10 s of wall time (a loaded machine stalls a process now and
    then; every timeout is still counted) and the autopilot's ``COM_OF_LOSS_T`` is 10 s of sim
    time (MAVSDK's own offboard stream is paced in wall time)."""

    backend = "tiltsil-autopilot"

    def __init__(self, mission, speed_factor: float = 1.0, out_dir: Path | None = None, seed: int = 0):
        self.dir = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="tiltsil-stack-"))
        self.dir.mkdir(parents=True, exist_ok=True)
        self.sim_port = _free_port(socket.SOCK_STREAM)
        self.api_port = _free_port()
        self.url = f"udpin://127.0.0.1:{self.api_port}"
        cfg = mission.vehicle
        src = Path(str(cfg.source))
        vehicle = str(src.resolve()) if src.is_file() else str(src)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil"]
        from tiltsil.bridge.px4_sitl import _LineLog

        self.bridge = subprocess.Popen(
            py + ["bridge", "--config", vehicle, "--link", f"tcp://127.0.0.1:{self.sim_port}", "--speed-factor", f"{speed_factor:g}",
                  "--max-peers", "1", "--json", "--lockstep-timeout-ms", "10000", "--seed", str(seed),
                  "--record-sensors", str(self.dir / "sensors.tlog")],  # the stream the autopilot's EKF saw (replay --estimate)
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True)
        self.autopilot = subprocess.Popen(
            py + ["autopilot", "--config", vehicle, "--speed-factor", f"{speed_factor or 1.0:g}", "--sim-port", str(self.sim_port),
                  "--mavsdk-port", str(self.api_port), "--mavsdk-local-port", str(_free_port()), "--qgc-port", "0",
                  "--param", "COM_OF_LOSS_T=10", "--estimator", getattr(mission, "estimator", "ekf"), "--json"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True)
        self._bridge_log = _LineLog(self.bridge.stderr, self.dir / "bridge.log", "bridge-log")
        self._ap_log = _LineLog(self.autopilot.stderr, self.dir / "autopilot.log", "autopilot-log")

    def wait_up(self, timeout_s: float = 600.0) -> None:
        """Until the autopilot has connected to the bridge (the bridge says ``peer 1
        connected``). Generous: a first run compiles the numba kernels (a minute or two)."""
        if self._bridge_log.wait_for("peer 1 connected", timeout_s) is None:
            tail = (self._bridge_log.tail(3) + " | " + self._ap_log.tail(3)).replace("\n", " | ")
            self.stop()
            raise TiltsilError(f"tiltsil bridge + autopilot did not come up within {timeout_s:g} s: {tail}")

    def alive(self) -> bool:
        return self.autopilot.poll() is None and self.bridge.poll() is None

    def stop(self) -> dict:
        import json

        out: dict = {}
        for name, p in (("autopilot", self.autopilot), ("bridge", self.bridge)):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                so, _ = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                so, _ = p.communicate()
            try:
                out[name] = json.loads(so) if so and so.strip() else {}
            except ValueError:
                out[name] = {}
        self._bridge_log.join(5)
        self._ap_log.join(5)
        sessions = out["bridge"].get("sessions") or [{}]
        return {"logs": str(self.dir), "autopilot_unanswered_steps": out["autopilot"].get("unanswered_steps"),
                "bridge_timeouts": out["bridge"].get("timeouts"),
                # per lockstep step, wall us: the bridge's work/send/steps_per_s, the autopilot's answer/send/after
                "bridge_step_wall_us": sessions[-1].get("step_wall_us"), "autopilot_step_wall_us": out["autopilot"].get("step_wall_us")}


class SitlHelper:
    """:class:`bridge.px4_sitl.Px4Sitl` as a mission-run helper."""

    backend = "px4-sitl"

    def __init__(self, px4, mission, instance: int | None, speed_factor: float, out_dir: Path):
        from tiltsil.bridge.px4_sitl import Px4Sitl, resolve_build

        self.sitl = Px4Sitl(resolve_build(px4), mission.vehicle, instance=instance, speed_factor=speed_factor or 1.0,
                            out_dir=out_dir, seed=mission.seed)
        self.sitl.start()
        self.url = self.sitl.endpoints.mavsdk_url

    def alive(self) -> bool:
        return self.sitl.alive()

    def stop(self) -> dict:
        st = self.sitl.stop().to_dict()
        return {"px4_console": st["console"], "ulogs": st["ulogs"], "bridge_timeouts": st["bridge"].get("timeouts"),
                "instance": st["instance"], "endpoints": st["endpoints"], "px4_run_files": st["run_files"]}


def backend_of_url(url: str) -> str | None:
    return "serial" if url.startswith("serial") else None
