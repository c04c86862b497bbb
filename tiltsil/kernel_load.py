"""Load cached numba kernels without numba's whole-compiler set-up (≈ 0.35 s of every command).

numba's ``Cache.load_overload`` calls ``target_context.refresh()`` before it reads a kernel from
the cache. The refresh imports and installs every lowering registry numba has -- the NumPy
ufunc tables (``numba.np.npyimpl``), ``numba.np.arraymath`` (which imports all of
``scipy.linalg`` just to see whether BLAS exists), typed containers, jitclass, random, ... --
about 0.37 s on the project's 2-core machine, of which a warm ``tiltsil envelope check`` (≈ 1.2 s)
needs none: a kernel read from the cache is machine code, already lowered and linked.

What a loaded kernel does need at run time is the symbols its object code links against:

* numba's C helpers, ``_Py_NoneStruct`` and the exception classes (installed when
  ``numba.core.base`` is imported), the math functions (installed when the CPU context is made);
* the NRT (reference-counted arrays): ``rtsys.initialize`` -- the only part of the refresh a load
  needs unconditionally (without it the first array a kernel allocates crashes);
* the hash secrets ``_numba_hashsecret_*`` (set by importing ``numba.cpython.hashing``): imported
  only when the kernel's cached object code names them;
* parfors' threading layer: the cached data carries its own ``reload_init`` for that.

:func:`install` replaces ``Cache.load_overload`` with a loader that does exactly that. A cache miss
is unchanged: numba's compiler refreshes both contexts itself before it compiles
(``numba.core.compiler.CompilerBase``), so a kernel compiled later in the same process sees every
registry. If numba's cache class lacks the private methods this relies on (another numba
version), :func:`install` leaves numba alone and the command is just slower.

Installed by the ``tiltsil`` command (``tiltsil.app.cli``) before the command runs; library users
may call it themselves; idempotent.
"""

from __future__ import annotations

_HASH_SYMBOL = b"_numba_hashsecret_"
_installed = False


def _mentions(data, needle: bytes) -> bool:
    """Whether any bytes object inside ``data`` (nested tuples/lists) contains ``needle``."""
    if isinstance(data, (bytes, bytearray)):
        return needle in data
    if isinstance(data, (tuple, list)):
        return any(_mentions(x, needle) for x in data)
    return False


def install() -> bool:
    """Use the lean cache loader in this process. True when it is (or already was) installed."""
    global _installed
    if _installed:
        return True
    from numba.core import caching

    cls = caching.Cache
    if not all(hasattr(cls, n) for n in ("load_overload", "_guard_against_spurious_io_errors", "_index_key")):
        return False
    from numba.core.runtime import rtsys

    original = cls.load_overload

    def load_overload(self, sig, target_context):
        try:
            enabled, cache_file, impl = self._enabled, self._cache_file, self._impl
        except AttributeError:  # a numba whose cache keeps other state: its own loader
            return original(self, sig, target_context)
        rtsys.initialize(target_context)  # idempotent; the rest of refresh() is for compiling
        with self._guard_against_spurious_io_errors():
            if not enabled:
                return None
            data = cache_file.load(self._index_key(sig, target_context.codegen()))
            if data is None:
                return None
            if _mentions(data, _HASH_SYMBOL):
                import numba.cpython.hashing  # noqa: F401  (installs the hash-secret symbols)
            return impl.rebuild(target_context, data)
        return None  # the guard swallowed an I/O error: a cache miss

    load_overload.__doc__ = cls.load_overload.__doc__
    cls.load_overload = load_overload
    _installed = True
    return True
