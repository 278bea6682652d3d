"""The compiled kernels' decorator: numba's ``njit``, cached on disk under a key of the sources.

Every compiled kernel of the hot path (``fmpc_shield.safe_set.quadratic_contacts``,
``fmpc_shield.qp.reach``, ``fmpc_shield.qp.pruning``, ``fmpc_shield.qp.condensed``,
``fmpc_shield.barriers.ellipse_distance``, ``fmpc_shield.certificates.circles``, the
quadrotor's ``fmpc_shield.models.quadrotor_maps`` and ``quadrotor_inner_loop``, ...) is declared
with ``@kernel``: ``numba.njit`` in nopython mode with an on-disk cache, so that a process after
the first loads the machine code instead of compiling it (``docs/bench/bench.md`` has the
compile and load times). There is one implementation of each kernel and no pure-numpy twin.

**The key.** numba's own cache checks only the file of the function it loads, not the files
of the kernels compiled into it (numba issue #1833): the ring clearance of
``fmpc_shield.certificates.circles`` links in the ellipse-distance kernels of
``fmpc_shield.barriers.ellipse_distance``, so after an edit of the latter numba would load the
old certificate. So every kernel of the package is cached under one key, ``fmpc_shield-<key>``:
16 hex digits of the SHA-256 of numba's version and the sources of every *kernel module* (each
``.py`` file of the package, ``fmpc_shield.envs`` and ``fmpc_shield.agents`` included, with a
line that starts with ``@kernel``; and this module). An edit of any kernel module changes the
key, and every kernel is compiled afresh into the new key's folder; nothing compiled from other
sources can be loaded. The key is computed once per process, at the first ``@kernel`` (reading
the package's sources: about 2 ms). A kernel may read, besides its arguments, only kernels and
constants of kernel modules (``tests/test_kernel_cache.py`` checks it), so the key covers
everything compiled into it. The key names a folder (rather than entering numba's index) so
that the caches of two versions of the sources (two branches) live side by side, and the warm
cache of given sources is one folder per place.

**Where the cache goes**, the first writable of:

1. ``$NUMBA_CACHE_DIR/fmpc_shield-<key>/<folder>_<hash>/`` when ``NUMBA_CACHE_DIR`` is set;
2. ``__pycache__/fmpc_shield-<key>/`` beside each kernel module (an editable or user-owned
   install);
3. ``$XDG_CACHE_HOME/numba/fmpc_shield-<key>/<folder>_<hash>/`` (else ``~/.cache/numba``) when
   the package folder is read-only (a system-wide install);
4. ``<temporary folder>/fmpc_shield-numba-<user>/fmpc_shield-<key>/<folder>_<hash>/``;

(``<folder>_<hash>``: the module's folder name and a hash of its path, numba's naming), and if
none is writable the kernels are compiled in each process, uncached (a ``RuntimeWarning`` says
so). Inside a key's folder numba's own checks still apply (its version, the Python version, the
CPU, each module's own source). The cache is numba's per-function cache with a locator of this
module (``_KeyedLocator``), set on each kernel's dispatcher: no global setting of numba's is
changed (``NUMBA_CACHE_DIR`` is read, never written), so other libraries' kernels cache as they
would without this package. A kernel declared with ``@kernel`` outside the package (a test's
module) goes to the same places under the package's key, with numba's check of its own file.
(numba's ``NUMBA_CACHE_LOCATOR_CLASSES``, when set, replaces the locator and the key with it.)

**Clearing it.** Old keys' folders are left behind (a change of sources or of numba leaves the
previous folder; a key's folders hold up to about 10 MB). ``python -m fmpc_shield cache``
lists them (``cache_folders``: every ``fmpc_shield-*`` folder at the four places above),
``python -m fmpc_shield cache clear`` removes them all (``clear_cache``; the next process
compiles afresh). Caches written before the key existed (``*.nbi``, ``*.nbc`` directly in
``__pycache__``) can be deleted as well.

**The cold start.** Each kernel's dispatcher is a ``fmpc_shield._tiers.TieredDispatcher``: in
the default tiered mode a call that misses the cache runs the kernel's Python source while a
compile server fills the cache (the same bits; a cold process steps at once), and in the
compile mode (``FMPC_SHIELD_JIT=compile``) the process compiles the kernel at its first call
(numba compiles lazily; no kernel has an eager signature, so importing compiles nothing and a
platform compiles only the kernels its steps call) and says so in one log line per batch of
compiles (``fmpc_shield._compile_log``: logger ``fmpc_shield._jit``, INFO, with the count, the
seconds and the folder). ``python -m fmpc_shield warmup`` compiles ahead of time what each
platform's first steps compile (``fmpc_shield.__main__``); ``scripts/cold_start.py`` measures
the cold and warm first steps and each kernel's compile. One option of ``kernel`` cuts compile
time where a kernel allows it: ``opt``, LLVM's optimisation level of the kernel's own passes,
through numba's per-function ``pipeline_class`` (a compiler whose code library runs LLVM's
function and module passes at that level; the machine code generation and every other kernel
keep numba's level). It changes no result bit (LLVM keeps IEEE semantics at every level;
``tests/test_kernel_cache.py`` checks it), and a kernel's options are in its module's source,
so the key follows a change of them. (numba's ``inline="always"`` was measured too: it made a
cold car step's compile about 1.5 times as long, numba's IR inliner types each call site anew.)
"""

from __future__ import annotations

import functools
import getpass
import hashlib
import importlib.util
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar, TypeVar, overload

import numba
from numba.core import config as numba_config
from numba.core.caching import FunctionCache, _CacheLocator
from numba.misc.appdirs import AppDirs

from fmpc_shield import _compile_log
from fmpc_shield._compile_log import cache_location, kernel_stats
from fmpc_shield._compile_log import flush as flush_compile_log
from fmpc_shield._tiers import TieredDispatcher
from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "cache_folders",
    "cache_location",
    "clear_cache",
    "flush_compile_log",
    "kernel",
    "kernel_modules",
    "kernel_stats",
    "source_key",
]

F = TypeVar("F", bound=Callable[..., Any])

#: A line that declares a kernel: what makes a module a kernel module.
_DECLARATION = re.compile(rb"^[ \t]*@kernel\b", re.MULTILINE)
#: The subpackages an editable install maps from folders outside ``fmpc_shield/`` (pyproject's
#: ``package-dir``; ``tests/test_kernel_cache.py`` checks this list against it).
_MAPPED = ("fmpc_shield.envs", "fmpc_shield.agents")
_PREFIX = "fmpc_shield-"


def _package_folders() -> list[tuple[str, Path]]:
    """``(package, folder)`` of the package's sources: ``fmpc_shield/``, and each mapped
    subpackage's folder where it lies outside it (an editable install)."""
    here = Path(__file__).resolve().parent
    folders = [("fmpc_shield", here)]
    for name in _MAPPED:
        try:
            spec = importlib.util.find_spec(name)  # finds it; imports nothing of it
        except (ImportError, ValueError):
            spec = None
        for location in (spec and spec.submodule_search_locations) or ():
            folder = Path(location).resolve()
            if folder != here and here not in folder.parents:
                folders.append((name, folder))
    return folders


@functools.cache
def _kernel_sources() -> tuple[tuple[str, Path, bytes], ...]:
    """``(name, path, source)`` of every kernel module, sorted by name (``pkg/sub/mod.py``)."""
    this = os.path.realpath(__file__)
    found = {}
    for package, folder in _package_folders():
        prefix, root = package.replace(".", "/"), str(folder)
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if d != "__pycache__" and not d.startswith(".")]
            for filename in filenames:
                if not filename.endswith(".py"):
                    continue
                path = os.path.join(dirpath, filename)
                with open(path, "rb") as f:
                    source = f.read()
                if path == this or (b"@kernel" in source and _DECLARATION.search(source)):
                    name = f"{prefix}/{Path(os.path.relpath(path, root)).as_posix()}"
                    found[name] = (name, Path(path), source)
    return tuple(found[name] for name in sorted(found))


def kernel_modules() -> tuple[str, ...]:
    """The kernel modules the key covers, as ``fmpc_shield/qp/pruning.py`` (sorted)."""
    return tuple(name for name, _, _ in _kernel_sources())


@functools.cache
def source_key() -> str:
    """The cache key: 16 hex digits of the SHA-256 of numba's version and every kernel
    module's name and source (computed once per process)."""
    digest = hashlib.sha256(f"numba {numba.__version__}\0".encode())
    for name, _, source in _kernel_sources():
        digest.update(f"{name}\0{len(source)}\0".encode())
        digest.update(source)
    return digest.hexdigest()[:16]


def _temporary_base() -> Path:
    """``fmpc_shield-numba-<user>`` in the temporary folder."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no user name (e.g. an unnamed uid in a container)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    return Path(tempfile.gettempdir(), f"fmpc_shield-numba-{user}")


def _user_base() -> Path:
    """numba's user cache folder (``$XDG_CACHE_HOME/numba``, else ``~/.cache/numba``)."""
    return Path(AppDirs(appname="numba", appauthor=False).user_cache_dir)


def _candidates(py_file: str) -> Iterator[Path]:
    """The folders for the kernels of ``py_file``, in the order of the module docstring (each
    computed only when the ones before it are not writable)."""
    folder, subpath = _PREFIX + source_key(), _CacheLocator.get_suitable_cache_subpath
    if numba_config.CACHE_DIR:
        yield Path(numba_config.CACHE_DIR, folder, subpath(py_file))
    yield Path(os.path.dirname(py_file), "__pycache__", folder)
    for base in (_user_base, _temporary_base):
        yield base() / folder / subpath(py_file)


@functools.cache
def _file_hash(path: str, st_mtime: float, st_size: int) -> str:
    """SHA-256 of a file's bytes (memoised on its stat, as numba does)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class _KeyedLocator(_CacheLocator):
    """numba's cache locator for ``@kernel``: the first writable of ``_candidates``; the
    source stamp is the hash of the kernel's own file (numba's own check, kept)."""

    def __init__(self, py_func: Callable[..., Any], py_file: str, path: Path) -> None:
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._path = str(path)

    def get_cache_path(self) -> str:
        return self._path

    def get_source_stamp(self) -> str:
        st = os.stat(self._py_file)
        return _file_hash(self._py_file, st.st_mtime, st.st_size)

    def get_disambiguator(self) -> str:
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func: Callable[..., Any], py_file: str) -> _KeyedLocator | None:
        if not os.path.isfile(py_file):  # not a module's file: no cache
            return None
        for path in _candidates(py_file):
            locator = cls(py_func, py_file, path)
            try:
                locator.ensure_cache_path()  # makes the folder and writes a file in it
            except OSError:
                continue
            return locator
        return None


class _KeyedCacheImpl(FunctionCache._impl_class):  # type: ignore[misc, name-defined]
    _locator_classes: ClassVar[list[type]] = [_KeyedLocator]


class _KeyedCache(FunctionCache):
    """numba's per-function cache with ``_KeyedLocator`` as its only locator."""

    _impl_class = _KeyedCacheImpl


def _lean_pipelines() -> Callable[[int], type] | None:
    """``opt -> `` a numba compiler class whose kernels' LLVM passes run at ``opt`` (numba's
    ``pipeline_class`` option: per kernel, no setting of numba's changed); None where this
    numba's code library lacks the methods it overrides (``opt`` is then ignored)."""
    from numba.core import codegen
    from numba.core.compiler import Compiler

    base = codegen.JITCodeLibrary
    if not all(hasattr(base, name) for name in ("_optimize_functions", "_optimize_final_module")):
        return None
    gen = codegen.JITCPUCodegen
    if not all(hasattr(gen, name) for name in ("_function_pass_manager", "_module_pass_manager")):
        return None

    class LeanLibrary(base):  # type: ignore[misc, valid-type]
        """numba's JIT code library with its function and full module passes at ``opt``."""

        opt: ClassVar[int] = 3

        def _optimize_functions(self, ll_module: Any) -> None:
            ll_module.data_layout = self._codegen._data_layout
            for func in ll_module.functions:
                fpm, pb = self._codegen._function_pass_manager(opt=self.opt)
                fpm.run(func, pb)

        def _optimize_final_module(self) -> None:
            cg = self._codegen
            cheap, cheap_pb = cg._module_pass_manager(
                loop_vectorize=cg._loopvect, slp_vectorize=False, opt=cg._opt_level, cost="cheap"
            )
            cheap.run(self._final_module, cheap_pb)
            if not numba_config.LLVM_REFPRUNE_PASS:
                self._final_module = codegen.remove_redundant_nrt_refct(self._final_module)
            full, full_pb = cg._module_pass_manager(opt=self.opt)
            full.run(self._final_module, full_pb)

    @functools.cache
    def pipeline(opt: int) -> type:
        library = type(f"LeanLibraryO{opt}", (LeanLibrary,), {"opt": opt})

        class LeanCompiler(Compiler):
            """numba's compiler with a ``LeanLibrary`` at ``opt`` for the kernel's code."""

            def compile_extra(self, func: Callable[..., Any]) -> Any:
                if self.state.library is None:
                    codegen_ = self.state.targetctx.codegen()
                    self.state.library = library(codegen_, func.__qualname__)
                    self.state.library.enable_object_caching()
                return super().compile_extra(func)

        LeanCompiler.__name__ = LeanCompiler.__qualname__ = f"LeanCompilerO{opt}"
        return LeanCompiler

    return pipeline


_LEAN_PIPELINES = _lean_pipelines()


@overload
def kernel(fn: F, /) -> F: ...
@overload
def kernel(*, opt: int | None = None, inline: bool = False) -> Callable[[F], F]: ...


def kernel(
    fn: F | None = None, /, *, opt: int | None = None, inline: bool = False
) -> F | Callable[[F], F]:
    """``fn`` compiled by ``numba.njit`` in nopython mode, cached on disk under the key of the
    package's kernel sources (module docstring): ``@kernel``, or ``@kernel(opt=...)`` with
    ``opt`` LLVM's optimisation level (0-3) of the passes over this kernel's code, for a kernel
    whose speed does not matter (less compile time, the same results); None is numba's
    (``NUMBA_OPT``, 3). Per kernel: no setting of numba's is changed, and the machine code
    generation keeps numba's level. ``@kernel(inline=True)``: numba's ``inline="always"``, the
    kernel's code written into every kernel that calls it (a call from Python is unchanged):
    for a kernel called in a loop with many array arguments, each of which a compiled call
    passes by value and reference-counts (the car certificate's scene, seven arrays through
    three call levels: ``docs/results/speed.md``, "Inlined scene kernels"). The same results;
    more to compile at each call site, so a caller calls it from one site where it can.

    Raises:
        InvalidArgumentError: ``opt`` out of its range, or ``inline`` not a bool.
    """
    if opt is not None and (not isinstance(opt, int) or isinstance(opt, bool) or not 0 <= opt <= 3):
        raise InvalidArgumentError(f"kernel: opt must be None or 0, 1, 2, 3; got {opt!r}")
    if not isinstance(inline, bool):
        raise InvalidArgumentError(f"kernel: inline must be True or False; got {inline!r}")
    if fn is None:
        declare = functools.partial(_declare, opt=opt, inline=inline, stacklevel=2)
        return declare  # type: ignore[return-value]
    return _declare(fn, opt, inline, stacklevel=3)


def _declare(fn: F, opt: int | None, inline: bool, stacklevel: int) -> F:
    """``kernel``'s work: the dispatcher, its cache, and the compile log's watch
    (``stacklevel``: the warning's, at the line that declares the kernel)."""
    options: dict[str, Any] = {}
    if opt is not None and _LEAN_PIPELINES is not None:
        options["pipeline_class"] = _LEAN_PIPELINES(opt)
    if numba_config.DISABLE_JIT:  # numba's switch: the plain function
        return fn
    targetoptions: dict[str, Any] = {"nopython": True, "boundscheck": None}  # numba.njit's
    if inline:
        targetoptions["inline"] = "always"
    dispatcher = TieredDispatcher(fn, locals={}, targetoptions=targetoptions, **options)
    try:
        dispatcher._cache = _KeyedCache(fn)  # what Dispatcher.enable_caching does
    except RuntimeError:  # numba's "no locator available": no writable folder
        warnings.warn(
            f"fmpc_shield: no writable folder for numba's cache; {fn.__qualname__} is compiled "
            "in every process (set NUMBA_CACHE_DIR to a writable folder)",
            RuntimeWarning,
            stacklevel=stacklevel,
        )
    _compile_log.watch(dispatcher)
    return dispatcher


def cache_folders() -> list[Path]:
    """Every key's folder (``fmpc_shield-*``, this key's and older ones) at the places of the
    module docstring: the package's ``__pycache__`` folders, ``$NUMBA_CACHE_DIR``, the user
    cache folder and the temporary one."""
    bases = [Path(folder, "__pycache__") for _, path, _ in _kernel_sources()
             for folder in [path.parent]]  # fmt: skip
    if numba_config.CACHE_DIR:
        bases.append(Path(numba_config.CACHE_DIR))
    bases += [_user_base(), _temporary_base()]
    found: dict[Path, None] = {}
    for base in bases:
        if base.is_dir():
            for path in sorted(base.glob(_PREFIX + "*")):
                if path.is_dir():
                    found[path] = None
    return list(found)


def clear_cache() -> list[Path]:
    """Remove every folder of ``cache_folders`` (this process's kernels keep what they loaded;
    the next process compiles afresh); returns the folders removed."""
    folders = cache_folders()
    for path in folders:
        shutil.rmtree(path, ignore_errors=True)
    return folders
