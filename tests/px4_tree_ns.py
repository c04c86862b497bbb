"""Test helper (run as a script inside a private mount namespace): a PX4 tree at the PX4 binary's
compile-time ``PX4_BINARY_DIR``, then ``tiltsil``'s :class:`Px4Sitl` on it (or, with
``--bare``, PX4 started without ``-w`` and data directory, the fault that isolation fixes).
Prints one JSON object: the tree's file list before/after (path, size, mtime), the console,
the status, and what ``/tmp`` holds afterwards.

    unshare -rm python tests/px4_tree_ns.py SHARED_PX4_DIR [--bare]

Everything it mounts (a tmpfs over the compile-time path's deepest existing ancestor, with
that ancestor's entries bound back in; a tmpfs on /tmp) exists only in the namespace and
vanishes with it: nothing is created on the machine.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path


def compile_time_dir(binary: Path) -> Path:
    """``PX4_BINARY_DIR`` as compiled into ``binary`` (the string ``<dir>/etc`` it falls back to)."""
    m = re.search(rb"(/[\x21-\x7e]*?/build/px4_sitl_[a-z_]+)/etc\x00", binary.read_bytes())
    if m is None:
        raise SystemExit(f"no compile-time build directory in {binary}")
    return Path(m.group(1).decode())


def _sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True)


def overlay_path(target: Path) -> None:
    """Make ``target`` creatable: a tmpfs over its deepest existing ancestor, that ancestor's
    entries bound back in (this mount namespace only)."""
    anc = target
    while not anc.exists():
        anc = anc.parent
    if anc == Path("/"):
        raise SystemExit("cannot overlay /")
    stage = Path("/tmp/.ancestor")
    stage.mkdir()
    _sh("mount", "--rbind", str(anc), str(stage))
    _sh("mount", "-t", "tmpfs", "none", str(anc))
    for e in stage.iterdir():
        dest = anc / e.name
        if e.is_symlink():
            os.symlink(os.readlink(e), dest)
        elif e.is_dir():
            dest.mkdir()
            _sh("mount", "--rbind", str(e), str(dest))
        else:
            dest.touch()
            _sh("mount", "--bind", str(e), str(dest))


def snapshot(root: Path) -> list:
    return sorted((str(p.relative_to(root)), p.lstat().st_size, p.lstat().st_mtime_ns) for p in root.rglob("*"))


def main() -> int:
    shared = Path(sys.argv[1]).resolve()
    bare = "--bare" in sys.argv
    _sh("mount", "-t", "tmpfs", "none", "/tmp")  # private /tmp: PX4's lock/socket files and the run dir
    ct = compile_time_dir(shared / "bin" / "px4")
    overlay_path(ct)
    ct.mkdir(parents=True)
    shutil.copytree(shared / "bin", ct / "bin", symlinks=True)
    shutil.copytree(shared / "etc", ct / "etc", symlinks=True)
    (ct / "rootfs").mkdir()  # as a built tree has it (PX4 makes only rootfs/N)
    for d, _, files in os.walk(ct):
        os.chmod(d, 0o755)
        for f in files:
            if not os.path.islink(os.path.join(d, f)):
                os.chmod(os.path.join(d, f), 0o755)
    before = snapshot(ct)
    out: dict = {"compile_time_dir": str(ct), "before": before}
    if bare:
        # PX4 as a user starts it by hand in its build: no -w, no data directory
        env = dict(os.environ, PX4_SIM_MODEL="none_iris", PATH=f"{ct / 'bin'}:{os.environ['PATH']}")
        p = subprocess.Popen([str(ct / "bin" / "px4"), "-d", "-i", "7"], cwd="/tmp", env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        lines = []
        for line in p.stdout:
            lines.append(line.rstrip())
            if "Waiting for simulator" in line or len(lines) > 400:  # rcS has run dataman and logger by then
                break
        os.killpg(p.pid, 15)
        p.wait(30)
        out["console"] = lines
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from tiltsil.bridge.px4_sitl import Px4Sitl, resolve_build
        from tiltsil.config import load_vehicle

        s = Px4Sitl(resolve_build(ct), load_vehicle("paper_pil"), instance=None, speed_factor=4.0, out_dir=Path("/tmp/out"))
        s.start()
        try:
            opened = s._px4_log.wait_for("Opened full log file", 60.0)
            s._px4_log.wait_for("Ready for takeoff", 60.0)  # some seconds of PX4 time: the ULog has data
            out["px4_command"] = s.px4_command()
        finally:
            st = s.stop()
        out["logger_line"] = opened
        out["console"] = Path(st.console).read_text().splitlines()
        out["status"] = st.to_dict()
        out["ulog_sizes"] = [Path(u).stat().st_size for u in st.ulogs]
    out["after"] = snapshot(ct)
    out["tmp"] = sorted(str(p.relative_to("/tmp")) for p in Path("/tmp").iterdir() if p.name != ".ancestor")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
