"""Checks on user-given paths, done before any computing starts.

* :func:`check_out_dir` — an output directory (``--out``) that can be created and written.
* :func:`safe_name` — a name from a mission or vehicle file that is used as a file name.

Both raise :class:`~tiltsil.errors.TiltsilError` with one line naming the flag or field and the
value, so the CLI exits 2 without a traceback.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from pathlib import Path

from .errors import TiltsilError

# Pseudo file systems where nothing a user asked for can be written (they may accept a write
# and lose it, or fail in odd ways later).
_PSEUDO_ROOTS = ("/proc", "/sys", "/dev")

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,127}$")


def _under_pseudo(p: Path) -> str | None:
    s = str(p)
    for root in _PSEUDO_ROOTS:
        if s == root or s.startswith(root + "/"):
            return root
    return None


def _read_only_fs(p: Path) -> bool:
    try:
        return bool(os.statvfs(p).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def check_out_dir(path: str | os.PathLike, flag: str = "--out", create: bool = True) -> Path:
    """Make sure ``path`` is (or can become) a writable directory and return it, resolved.

    Refuses, with one line naming ``flag`` and the path: an existing file, a path below a file,
    a directory the user cannot write to, anything under ``/proc``, ``/sys`` or ``/dev``.
    With ``create`` (the default) the directory and its parents are made, and a probe file is
    created and removed inside it, so a later write will not fail half-way through a run.
    """
    raw = str(path)
    if raw.strip() == "":
        raise TiltsilError(f"{flag}: empty path")
    p = Path(os.path.abspath(os.path.expanduser(raw)))
    root = _under_pseudo(Path(os.path.realpath(p))) or _under_pseudo(p)
    if root is not None:
        raise TiltsilError(f"{flag} {raw}: is under {root}, a system pseudo file system; choose another directory")
    # Walk up to the first component that exists; every existing one must be a directory.
    probe = p
    while not probe.exists():
        if probe.is_symlink():  # dangling symlink
            raise TiltsilError(f"{flag} {raw}: {probe} is a broken symbolic link")
        parent = probe.parent
        if parent == probe:
            break
        probe = parent
    if probe.exists() and not probe.is_dir():
        if probe == p:
            raise TiltsilError(f"{flag} {raw}: is a file, not a directory")
        raise TiltsilError(f"{flag} {raw}: {probe} is a file, so no directory can be made under it")
    if not os.access(probe, os.W_OK | os.X_OK):
        why = "on a read-only file system" if _read_only_fs(probe) else "not writable"
        what = f"is {why}" if probe == p else f"cannot be created ({probe} is {why})"
        raise TiltsilError(f"{flag} {raw}: {what}")
    if not create:
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TiltsilError(f"{flag} {raw}: cannot create directory ({e.strerror or e})") from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tiltsil-probe.", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        reason = "read-only file system" if e.errno == errno.EROFS else (e.strerror or str(e))
        raise TiltsilError(f"{flag} {raw}: cannot write there ({reason})") from None
    return p


def safe_name(value: object, field: str = "name") -> str:
    """Return ``value`` if it can be used as one file name (letters, digits, ``. _ + -``, not
    starting with a dot or dash, at most 128 characters); else raise naming ``field``.

    This keeps a mission or vehicle ``name`` such as ``../../x`` or ``/abs/x`` from writing
    outside ``--out``.
    """
    if not isinstance(value, str) or not _SAFE_NAME.match(value) or value in (".", ".."):
        raise TiltsilError(
            f"{field} = {value!r}: not a safe file name (use letters, digits and . _ + -,"
            " no '/', not starting with '.' or '-', at most 128 characters)"
        )
    return value
