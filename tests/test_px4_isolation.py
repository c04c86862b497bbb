"""PX4 SITL isolated from the user's PX4 trees, instances across namespaces, a user's own PX4.

* **Compile-time tree present** (``tests/px4_tree_ns.py`` in a private mount namespace puts a
  PX4 tree at the binary's compile-time ``PX4_BINARY_DIR``): started by tiltsil, PX4 writes
  nothing there -- the tree's files (sizes, mtimes) are unchanged, its console has no
  ``working directory`` line, its parameters, dataman and ULog are in tiltsil's run directory
  and the ULog is listed. The same tree with PX4 started bare (``px4 -d -i 7``) is written
  into (``working directory .../rootfs/7``): the check catches the fault it guards against.
* **Two ``mission run --px4`` at once in two network namespaces** sharing one ``/tmp``: they
  take different instances (PX4's ``/tmp/px4_lock-N`` is shared) and both fly; the PX4 tree is
  a user's checkout layout elsewhere (``fork/build/px4_sitl_default``, given as ``fork``),
  left unchanged; the output functions are read back from PX4's parameters.

Run in a private namespace: ``unshare -rnm sh -c 'mount -t tmpfs none /tmp; ip link set lo up; pytest ...'``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.bridge.px4_sitl import find_build

ROOT = Path(__file__).resolve().parents[1]
BUILD = find_build(os.environ.get("TILTSIL_PX4"), search=(ROOT.parent / "shared" / "px4-sitl",))
pytestmark = pytest.mark.skipif(BUILD is None, reason="no PX4 SITL build: set TILTSIL_PX4 or provide ../shared/px4-sitl")


def _ns(*cmd: str, net: bool = True, **kw) -> subprocess.CompletedProcess:
    """``cmd`` in a new user + mount (+ network, loopback up) namespace."""
    flags = "-rm" + ("n" if net else "")
    script = ("ip link set lo up && " if net else "") + 'exec "$@"'
    probe = subprocess.run(["unshare", flags, "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no private namespaces here (unshare {flags}: {probe.stderr.decode().strip()})")
    return subprocess.run(["unshare", flags, "sh", "-c", script, "sh", *cmd], capture_output=True, text=True, cwd=ROOT, **kw)


def _in_tree_ns(*args: str) -> dict:
    r = _ns(sys.executable, str(ROOT / "tests" / "px4_tree_ns.py"), str(BUILD.root), *args, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_nothing_written_into_the_compile_time_tree_and_the_ulog_is_listed():
    d = _in_tree_ns()
    ct = d["compile_time_dir"]
    assert ct.endswith("/build/px4_sitl_default")
    assert d["after"] == d["before"]  # not one file added, grown or touched in the user's build
    assert not any("working directory" in ln for ln in d["console"])
    assert d["logger_line"] and "./log/" in d["logger_line"]  # relative to the working directory -w
    st = d["status"]
    cmd = d["px4_command"]
    assert cmd[cmd.index("-w") + 1] == st["run_dir"] + "/rootfs" and cmd[-1] == st["run_dir"] + "/px4/etc"
    files = st["run_files"]
    # (parameters.bson appears once PX4 saves a parameter; dataman and the ULog at once)
    assert "dataman" in files and any(f.startswith("log/") and f.endswith(".ulg") for f in files), files
    assert st["ulogs"] and all(n > 0 for n in d["ulog_sizes"])
    assert st["px4_exit"] == 0 and st["instance"] == 0
    # /tmp holds PX4's own socket file (hard-coded by PX4), tiltsil's selection lock and the --out dir; the run dir is gone
    # (a NUMBA_CACHE_DIR under /tmp, as a cold-cache run sets it, is numba's, created in the namespace)
    numba_dir = Path(os.environ.get("NUMBA_CACHE_DIR", "/nonexistent"))
    tmp = [x for x in d["tmp"] if not (numba_dir.parent == Path("/tmp") and x == numba_dir.name)]
    assert tmp == ["out", "px4-sock-0", "tiltsil-px4-instances.lock"], d["tmp"]


def test_bare_px4_writes_into_the_compile_time_tree():
    """The fault the test above guards against, shown on the same set-up."""
    d = _in_tree_ns("--bare")
    ct = d["compile_time_dir"]
    assert any(f"working directory {ct}/rootfs/7" in ln for ln in d["console"]), d["console"][-5:]
    added = {p for p, _, _ in d["after"]} - {p for p, _, _ in d["before"]}
    assert {"rootfs/7/etc", "rootfs/7/log", "rootfs/7/eeprom"} <= added  # its etc link, log/ and eeprom/ in the user's build


MISSION = ROOT / "tests" / "missions" / "hitl_short.toml"


def test_two_mission_runs_in_two_network_namespaces_both_fly(tmp_path):
    """Each ``tiltsil mission run --px4 fork`` in its own network namespace (ports cannot
    collide), one ``/tmp`` (PX4's lock files can): the second takes instance 1, both fly."""
    fork = tmp_path / "fork"
    shutil.copytree(BUILD.root, fork / "build" / "px4_sitl_default", symlinks=True)
    (fork / "README.md").write_text("a user's PX4-Autopilot fork\n")
    for d, _, files in os.walk(fork):
        os.chmod(d, 0o755)
        for f in files:
            p = os.path.join(d, f)
            if not os.path.islink(p):
                os.chmod(p, 0o755)
    before = sorted((str(p), p.lstat().st_size, p.lstat().st_mtime_ns) for p in fork.rglob("*"))
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    pre = ["unshare", "-n"] if probe.returncode == 0 else ["unshare", "-rn"]
    procs = []
    for k in (0, 1):
        cmd = pre + ["sh", "-c", 'ip link set lo up && exec "$@"', "sh", sys.executable, "-m", "tiltsil", "mission", "run", str(MISSION),
                     "--px4", str(fork), "--speed-factor", "1", "--json", "--out", str(tmp_path / f"run{k}")]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT))
    outs = [p.communicate(timeout=400) for p in procs]
    sums = []
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, "\n---\n".join(e[-2500:] for _, e in outs)
        sums.append(json.loads(out))
    assert sorted(s["helpers"]["instance"] for s in sums) == [0, 1]
    for s in sums:
        n = s["helpers"]["instance"]
        assert s["status"] == "finished" and s["steps_completed"] == 3, (s.get("verdict_reasons"), s.get("statustexts"))
        assert s["helpers"]["endpoints"]["api_udp_port"] == 14540 + n and s["helpers"]["endpoints"]["lock_file"] == f"/tmp/px4_lock-{n}"
        assert s["helpers"]["ulogs"]
        of = s["output_functions"]
        assert of["source"].startswith("PWM_MAIN_FUNC1..8 read from the autopilot")
        assert of["functions"] == {str(i): f for i, f in zip(range(1, 9), (101, 102, 103, 104, 201, 202, 203, 204))}
    assert sorted((str(p), p.lstat().st_size, p.lstat().st_mtime_ns) for p in fork.rglob("*")) == before
