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

NRT's own LLVM library (its incref/decref, compiled from IR in every process, ≈ 40 ms) is linked
into each kernel's object code, so a loaded kernel does not need it: it is compiled when first
asked for (by a compile), not at the first load.

:func:`install` replaces ``Cache.load_overload`` with a loader that does exactly that. A cache miss
is unchanged: numba's compiler refreshes both contexts itself before it compiles
(``numba.core.compiler.CompilerBase``), so a kernel compiled later in the same process sees every
registry. If numba's cache class lacks the private methods this relies on (another numba
version), :func:`install` leaves numba alone and the command is just slower.

Besides the refresh, a load pays three other things a cached kernel does not need (numba 0.68):

* ``numba.core.entrypoints.init_all`` (run before every dispatch) scans every installed
  distribution's entry points for ``numba_extensions`` (≈ 20 ms); it is deferred to the first
  compile, which still runs it before the compiler does anything;
* ``typeof`` of an ndarray asks ``isinstance(val, np.ma.MaskedArray)``, importing ``numpy.ma``
  (≈ 25 ms); no masked array can exist before ``numpy.ma`` is imported, so the question is skipped
  until then;
* a kernel's environment is rebuilt with its module's globals, importing that module: for the
  array helpers numba inlines that is ``numba.np.arrayobj`` and what it imports (≈ 50 ms). Those
  helpers are nopython code, which reads only its environment's constants (object-mode code reads
  the globals), so an environment of a numba module not yet imported gets a dict holding just its
  ``__name__`` (what numba's own pickling of the environment reads).

numba's import runs with the garbage collector paused and its objects frozen afterwards
(:func:`gc_paused`): nothing it creates is garbage, and every later collection would walk them.

Each ``@njit(cache=True)`` also tests, when its module is imported, that its cache folder is
writable (a temporary file created and deleted); once per folder is enough.

And the import of numba itself (:func:`install_on_import`) skips two optional imports numba makes
only for checks: ``scipy`` (a version check; tiltsil requires a recent SciPy) and ``yaml`` (for a
``.numba_config.yaml`` in the working directory, so not skipped when there is one).

Installed by the ``tiltsil`` command (``tiltsil.app.cli``) through :func:`install_on_import`: the
moment a command first imports numba (``--help``, or a command that never needs numba, pays
nothing); library users may call :func:`install` themselves; idempotent.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys

_HASH_SYMBOL = b"_numba_hashsecret_"
_installed = False
_entrypoints_deferred = False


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
        _initialize_nrt(rtsys, target_context)  # idempotent; the rest of refresh() is for compiling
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
    _memoize_cache_path_check(caching)
    _defer_entrypoints()
    _lean_typeof_ndarray()
    _lean_environments()
    return True


def _memoize_cache_path_check(caching) -> None:
    """Every ``@njit(cache=True)`` checks, as its module is imported, that its cache folder is
    writable by creating and deleting a temporary file there (≈ 0.5 ms a kernel, ~50 kernels in an
    ``envelope check``). One check per folder per process: a folder found writable is not checked
    again while it exists."""
    cls = getattr(caching, "_CacheLocator", None)
    numba_ensure = getattr(cls, "ensure_cache_path", None)
    if numba_ensure is None or getattr(numba_ensure, "_tiltsil_lean", False):
        return
    writable: set[str] = set()

    def ensure_cache_path(self):
        path = self.get_cache_path()
        if path in writable and os.path.isdir(path):
            return
        numba_ensure(self)
        writable.add(path)

    ensure_cache_path._tiltsil_lean = True
    ensure_cache_path.__doc__ = numba_ensure.__doc__
    cls.ensure_cache_path = ensure_cache_path


def _initialize_nrt(rtsys, ctx) -> None:
    """``rtsys.initialize(ctx)`` without compiling NRT's own LLVM library (≈ 40 ms) until it is
    first asked for: a kernel read from the cache has NRT's functions linked into its object code
    and needs only the C helpers' symbols; the library is what a compile links against
    (``rtsys.library``, also read for an unresolved symbol's abort stub), so the first reader
    compiles it exactly as numba would."""
    if rtsys._init:
        return
    cls = type(rtsys)
    if not isinstance(getattr(cls, "library", None), property) or not hasattr(rtsys, "_init_guard"):
        rtsys.initialize(ctx)  # another numba: its own initialisation
        return
    from llvmlite import binding as ll
    from numba.core import config
    from numba.core.compiler_lock import global_compiler_lock
    from numba.core.runtime import _nrt_python as _nrt
    from numba.core.runtime import nrtdynmod

    class _LazyLibraryRuntime(cls):
        @property
        def library(self):
            self._init_guard()
            if self._library is None:
                with global_compiler_lock:
                    if self._library is None:
                        self._library = nrtdynmod.compile_nrt_functions(self._library_ctx)
            return self._library

    with global_compiler_lock:
        if rtsys._init:
            return
        if config.NRT_STATS:
            _nrt.memsys_enable_stats()
        for py_name, c_address in _nrt.c_helpers.items():  # as numba registers them
            ll.add_symbol(py_name if py_name.startswith("_") else "NRT_" + py_name, c_address)
        rtsys._library = None
        rtsys._library_ctx = ctx
        rtsys.__class__ = _LazyLibraryRuntime
        rtsys._init = True


def _run_deferred_entrypoints() -> None:
    """Run numba's extension entry points now if :func:`_defer_entrypoints` held them back."""
    global _entrypoints_deferred
    if not _entrypoints_deferred:
        return
    _entrypoints_deferred = False
    from numba.core import entrypoints

    entrypoints._already_initialized = False
    entrypoints.init_all()


def _defer_entrypoints() -> None:
    """numba scans the installed distributions for ``numba_extensions`` before every dispatch, a
    load from the cache included; a loaded kernel needs no extension. Hold the scan back until
    numba first compiles (the ``numba:compile`` event starts before the compiler runs)."""
    global _entrypoints_deferred
    try:
        from numba.core import entrypoints, event
    except ImportError:
        return
    if getattr(entrypoints, "_already_initialized", True):
        return  # already run (or another numba): nothing to save
    entrypoints._already_initialized = True
    _entrypoints_deferred = True

    class _OnCompile(event.Listener):
        def on_start(self, ev):
            _run_deferred_entrypoints()

        def on_end(self, ev):
            pass

    event.register("numba:compile", _OnCompile())


def _lean_typeof_ndarray() -> None:
    """numba's ``typeof`` of an ndarray first rules out a masked array, importing ``numpy.ma``;
    before ``numpy.ma`` is imported no masked array exists, so the same answer without it."""
    try:
        import numpy as np
        from numba.core import errors, types
        from numba.core.typing.typeof import typeof_impl
        from numba.np import numpy_support
    except ImportError:
        return
    numba_typeof = typeof_impl.dispatch(np.ndarray)
    if getattr(numba_typeof, "_tiltsil_lean", False):
        return

    def _typeof_ndarray(val, c):
        if "numpy.ma" in sys.modules:
            return numba_typeof(val, c)
        try:
            dtype = numpy_support.from_dtype(val.dtype)
        except errors.NumbaNotImplementedError:
            raise errors.NumbaValueError(f"Unsupported array dtype: {val.dtype}") from None
        layout = numpy_support.map_layout(val)
        return types.Array(dtype, val.ndim, layout, readonly=not val.flags.writeable)

    _typeof_ndarray._tiltsil_lean = True
    typeof_impl.register(np.ndarray)(_typeof_ndarray)


def _lean_environments() -> None:
    """A cached kernel's environments are rebuilt by ``numba.core.environment._rebuild_env``,
    which imports each environment's module for its globals. For a numba module not yet imported
    (the inlined array helpers of ``numba.np.arrayobj``: nopython code, which never reads its
    globals) give the environment only its ``__name__``."""
    try:
        from numba.core import environment
    except ImportError:
        return
    numba_rebuild = environment._rebuild_env
    if getattr(numba_rebuild, "_tiltsil_lean", False):
        return
    Environment = environment.Environment

    def _rebuild_env(modname, consts, env_name):
        if not (isinstance(modname, str) and modname.startswith("numba.") and modname not in sys.modules):
            return numba_rebuild(modname, consts, env_name)
        env = environment.lookup_environment(env_name)
        if env is not None:
            return env
        env = Environment({"__name__": modname})
        env.consts[:] = consts
        env.env_name = env_name
        Environment._memo[env_name] = env
        return env

    _rebuild_env._tiltsil_lean = True
    environment._rebuild_env = _rebuild_env


# ------------------------------------------------------------------ the import of numba itself
def _skippable_imports() -> list[str]:
    """The optional imports numba's ``__init__``/config make only for a check, safe to skip now."""
    names = []
    if "scipy" not in sys.modules:
        names.append("scipy")  # numba's "SciPy >= 1.0" check (tiltsil requires SciPy >= 1.11)
    if "yaml" not in sys.modules and not os.path.isfile(".numba_config.yaml"):
        names.append("yaml")  # numba reads ./.numba_config.yaml with it; there is none
    return names


def _after_numba_import() -> None:
    try:
        from tiltsil import compile_notice

        compile_notice.install()
        install()
    except Exception:  # another numba: it runs as it is, just slower to start
        pass


@contextlib.contextmanager
def gc_paused():
    """No garbage collection while a big import runs (numba's, matplotlib's: ~100k objects, none of
    them garbage); afterwards they are moved to the permanent generation (``gc.freeze``) so later
    collections do not walk them again. ~40 ms of an ``envelope check``'s collections."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was:
            gc.enable()


class _NumbaLoader:  # (not importlib.abc's classes: importing them costs ~10 ms)
    """numba's own loader, with the skippable imports hidden while numba's ``__init__`` runs and the
    lean loader installed once it has."""

    def __init__(self, inner):
        self._inner = inner

    def create_module(self, spec):
        return self._inner.create_module(spec)

    def exec_module(self, module):
        hidden = [n for n in _skippable_imports() if sys.modules.setdefault(n, None) is None]
        with gc_paused():
            self._inner.exec_module(module)
            for n in hidden:
                if sys.modules.get(n, 0) is None:
                    del sys.modules[n]
            module.__loader__ = self._inner  # numba's module as if loaded by its own loader
            if getattr(module, "__spec__", None) is not None:
                module.__spec__.loader = self._inner
        _after_numba_import()


class _NumbaFinder:
    def find_spec(self, fullname, path=None, target=None):
        if fullname != "numba":
            return None
        _remove_finder()
        import importlib.util

        spec = importlib.util.find_spec("numba")
        if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _NumbaLoader(spec.loader)
        return spec


_finder = _NumbaFinder()


def _remove_finder() -> None:
    try:
        sys.meta_path.remove(_finder)
    except ValueError:
        pass


def install_on_import() -> None:
    """Install the compile notice (:mod:`tiltsil.compile_notice`) and the lean loader the moment
    numba is first imported, and import numba without the optional imports it makes only for
    checks (module docstring); at once if numba already is imported. A command that never imports
    numba pays nothing. Idempotent."""
    if "numba" in sys.modules:
        _after_numba_import()
    elif _finder not in sys.meta_path:
        sys.meta_path.insert(0, _finder)
