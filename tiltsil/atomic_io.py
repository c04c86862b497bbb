"""Crash-safe output files: every result is written to a temporary file in the destination
directory and renamed over the target (``os.replace`` is atomic on POSIX), so an interrupted run
(Ctrl-C, a crash) leaves the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

from .errors import TiltsilError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def ensure_dir(path: str | Path) -> Path:
    """Create ``path`` (and parents); a failure is one :class:`TiltsilError` line."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TiltsilError(f"{p}: cannot create output directory ({e.strerror})") from None
    if not p.is_dir():
        raise TiltsilError(f"{p}: not a directory")
    return p


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str):
    """Open a temporary file beside ``path``; on a clean exit it is synced and renamed onto
    ``path``, on any exception it is removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; results get the usual permissions
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_open(path, "w") as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def save_png(fig, path: str | Path, dpi: int = 130, **savefig_kw) -> Path:
    """Render a matplotlib figure to PNG in memory, write it atomically, close the figure."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kw)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
