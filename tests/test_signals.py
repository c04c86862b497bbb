"""SIGINT / SIGTERM stop every long-running command within 2 s at any moment, including a cold
start inside numba's compiler (tiltsil.signals). Each child gets an empty NUMBA_CACHE_DIR, so it
compiles; the test waits for an observable condition -- llvmlite (numba's compiler) mapped into
the child, and for the autopilot its start-up line -- never a fixed sleep, then signals."""

from __future__ import annotations

import signal
import socket
import time
from pathlib import Path

import pytest
from _procs import Proc, free_port


def _llvm_loaded(pid: int) -> bool:
    try:
        return "llvmlite" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _llvm_loaded_in_tree(pid: int) -> bool:
    """llvmlite loaded by ``pid`` or any process below it (a campaign's Dask workers: the
    ``campaign run`` process itself imports no numba when it only schedules)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents.setdefault(ppid, []).append(int(d.name))
    todo = [pid]
    while todo:
        q = todo.pop()
        if _llvm_loaded(q):
            return True
        todo.extend(parents.get(q, []))
    return False


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout} s")
        time.sleep(0.01)  # polling an observable condition, not synchronising by time


def _commands(tmp: Path):
    sim_port = free_port()
    bridge_port = free_port()
    return {
        "autopilot": (["autopilot", "--sim-port", str(sim_port), "--mavsdk-local-port", str(free_port(socket.SOCK_DGRAM)),
                       "--qgc-port", "0"], "sysid", None),
        "bridge": (["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{bridge_port}"], "waiting for PX4",
                   bridge_port),
        "fly": (["fly", "pil_beta61", "--out", str(tmp / "fly"), "--no-plots"], None, None),
        "reproduce": (["reproduce", "--out", str(tmp / "rep"), "--configs", "paper_pil", "--no-flights"], None, None),
        "envelope": (["envelope", "grid", "--config", "paper_pil", "--out", str(tmp / "env")], None, None),
    }


@pytest.mark.parametrize("name, sig", [("autopilot", signal.SIGTERM), ("bridge", signal.SIGINT), ("fly", signal.SIGTERM),
                                       ("reproduce", signal.SIGINT), ("envelope", signal.SIGTERM)])
def test_signal_stops_a_cold_start_within_2_s(tmp_path, name, sig):
    args, line, connect_port = _commands(tmp_path)[name]
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    p = Proc(args, env={"NUMBA_CACHE_DIR": str(cache)})
    try:
        if line:
            p.wait_line(line, timeout=120)
        if connect_port:  # a PX4 connects: the bridge builds (compiles) its physics now
            c = socket.create_connection(("127.0.0.1", connect_port), timeout=30)
        _wait(lambda: _llvm_loaded(p.p.pid) or not p.alive(), 120, "numba compiler loaded")
        assert p.alive(), p.stderr
        t0 = time.monotonic()
        p.p.send_signal(sig)
        p.p.wait(timeout=30)
        took = time.monotonic() - t0
        if connect_port:
            c.close()
    finally:
        p.kill()
    code, _ = p.stop()
    assert took < 2.0, f"{name} took {took:.2f} s to stop:\n{p.stderr}"
    assert code in (0, 130, 128 + sig), p.stderr
    assert "Traceback" not in p.stderr, p.stderr


def test_signal_mid_flight_stops_within_2_s_with_a_finished_log(tmp_path):
    """Warm, in the middle of a flight: the loop stops at a tick and the log is finished."""
    out = tmp_path / "out"
    p = Proc(["fly", "pil_beta61", "--out", str(out), "--no-plots", "--json"])
    try:
        _wait(lambda: (out / "pil_beta61.mcap.part").exists() or not p.alive(), 180, "a log being written")
        assert p.alive(), p.stderr
        t0 = time.monotonic()
        p.p.send_signal(signal.SIGINT)
        p.p.wait(timeout=30)
        took = time.monotonic() - t0
    finally:
        p.kill()
    code, _ = p.stop()
    assert took < 2.0 and code == 130, (took, code, p.stderr)
    assert (out / "pil_beta61.mcap").exists() and not (out / "pil_beta61.mcap.part").exists()


_BUSY = """
import sys, threading
from tiltsil.signals import StopSignals
with StopSignals("probe") as stop:
    try:
        print("ready", flush=True)
        while True:  # bytecode in the main thread: the KeyboardInterrupt lands here
            pass
    except KeyboardInterrupt:
        print("interrupted by", stop.signum, flush=True)
        sys.exit(stop.exit_code)
"""


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_one_signal_is_one_signal_named_by_its_own_name(sig, code):
    """Reproducer: one SIGTERM exited 130 printing "SIGINT: stopped (second signal)" -- the
    SIGINT that interrupt_main() trips to raise KeyboardInterrupt was taken for a second signal."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _BUSY], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    p.send_signal(sig)
    out, err = p.communicate(timeout=30)
    assert p.returncode == code, (out, err)
    assert f"interrupted by {int(sig)}" in out and "second signal" not in err, (out, err)


def test_campaign_run_sigterm_exits_143_naming_sigterm(tmp_path):
    """The reproducer itself: one SIGTERM to ``campaign run`` -> 143, SIGTERM named."""
    from test_campaign import _campaign

    c = _campaign(tmp_path, "seed = { values = [1, 2, 3, 4] }", hold_s=30.0)
    out = tmp_path / "out"
    p = Proc(["campaign", "run", str(c), "--out", str(out), "--workers", "1"])
    try:
        p.wait_line("campaign t:", 120)
        _wait(lambda: _llvm_loaded_in_tree(p.p.pid) or not p.alive(), 120, "flights starting")
        p.p.send_signal(signal.SIGTERM)
        p.p.wait(timeout=60)
    finally:
        p.kill()
    code, _ = p.stop()
    assert code == 143, p.stderr
    assert "second signal" not in p.stderr and "SIGINT" not in p.stderr, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
