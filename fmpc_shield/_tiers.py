"""Kernels that run as Python while a compile server fills the cache: a cold start in seconds.

A process whose numba cache is empty used to compile each kernel at its first call, in the
process, before the call returned: 10 s to the first shielded step on a quiet machine, 17-30 s
under load. Under the *tiered* mode (the default) a kernel's first call with given argument
types that misses the cache runs the kernel's own Python source (``py_func``) instead, and asks
a *compile server* (a second Python process started at the first such call, ``_BOOT``: it
imports the same copy of the package) to compile that signature into the cache. When the
server says it is done, the next call loads the machine code from the cache (milliseconds) and
every later call runs it. The process thus steps at once, interpreted (a car step 20-80 ms
instead of 0.7 ms), while the compiling happens beside it; the cache the server fills is the
one every later process loads (``docs/results/speed.md``, "The tiered cold start").

**The same bits.** Tiering may change where a kernel runs, never what it returns: a kernel's
source run as Python gives the compiled kernel's results bit for bit (no kernel uses fast-math,
numba's LLVM passes keep IEEE order, and every scalar function is the C library's in both, but
for CPython's own ``math.hypot``: the tiers run the source with ``_MATH``, whose ``hypot`` is the
C library's). ``tests/test_tiers.py`` checks it on seeded rollouts of every registered id in
the ``interpret`` mode, on random inputs of single kernels, and that a tiered process's
rollouts equal a compiling process's. Floating-point warnings of the interpreted run are
silenced (the compiled kernels raise none).

**Which calls are served.** A call from Python into a kernel (not a kernel's call of another
kernel, which runs in its caller's tier) of a kernel of this package's modules with a writable
cache (``fmpc_shield._jit``); a kernel defined in a function, outside the package or without a
cache compiles in the process as before, and so does every call once the server has failed. The
server compiles the signatures in the order asked (a kernel compiles the kernels it calls with
it), exits after ``IDLE_S`` seconds without a request (a later miss starts a new one) and, when
the process that started it exits, finishes what it was asked and exits.

**The mode**, read once from ``FMPC_SHIELD_JIT`` at import: ``tiered`` (default), ``compile``
(numba's way: compile in the process at the first call; the server itself runs so, and so do
the tests) or ``interpret`` (every kernel as Python, never compiled: 30-100 times slower; what
the tests compare with the compiled bits, and a debugger can step into). A process forked after
the server started asks a server of its own.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import subprocess
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numba.core.caching import NullCache
from numba.core.compiler_lock import global_compiler_lock
from numba.core.dispatcher import OmittedArg
from numba.core.registry import CPUDispatcher

from fmpc_shield.errors import InvalidArgumentError

__all__ = [
    "IDLE_S",
    "MODES",
    "MODE_VAR",
    "TieredDispatcher",
    "compiling",
    "mode",
    "serve",
    "server_pid",
]

#: The environment variable that chooses the mode, and its values (the first is the default).
MODE_VAR = "FMPC_SHIELD_JIT"
MODES = ("tiered", "compile", "interpret")
#: Seconds the compile server waits for a request before it exits.
IDLE_S = 60.0
_log = logging.getLogger("fmpc_shield._jit")
#: The server's command: this very package (its folder put first only where the interpreter's
#: own path would import another copy, so a site-packages folder never shadows the stdlib).
_BOOT = """import importlib.util, os, sys
root = sys.argv[1]
spec = importlib.util.find_spec("fmpc_shield")
if spec is None or not os.path.abspath(spec.origin).startswith(os.path.join(root, "")):
    sys.path.insert(0, root)
from fmpc_shield._tiers import _serve_main
_serve_main(sys.argv[2:])
"""


def _read_mode() -> str:
    value = os.environ.get(MODE_VAR, MODES[0]).strip().lower() or MODES[0]
    if value not in MODES:
        raise InvalidArgumentError(f"{MODE_VAR} must be one of {', '.join(MODES)}; got {value!r}")
    return value


def _c_hypot(x: float, y: float) -> float:
    """The C library's ``hypot``, which numba's ``math.hypot`` calls (numpy's ``hypot`` calls
    it too); CPython's ``math.hypot`` has its own rounding, 1 ulp apart on about 0.6% of inputs."""
    return float(np.hypot(x, y))


#: ``math`` as compiled kernels see it: CPython's, but for ``hypot`` (the only function of those
#: the kernels call whose CPython and numba bits differ: ``tests/test_tiers.py``).
_MATH = types.ModuleType("math", "math with the C library's hypot (fmpc_shield._tiers)")
_MATH.__dict__.update({k: v for k, v in vars(math).items() if not k.startswith("__")})
_MATH.hypot = _c_hypot  # type: ignore[attr-defined]


class _Depth(threading.local):
    """How deep this thread is in interpreted kernels (0: in Python outside any), and whether
    it compiles here whatever the mode (``compiling``)."""

    depth = 0
    compile_here = False


class _Server:
    """This process's end of one compile server: the request pipe, and a thread that reads the
    replies into ``done`` (request numbers) until the server exits."""

    def __init__(self) -> None:
        req_r, req_w = os.pipe()
        rep_r, rep_w = os.pipe()
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = {**os.environ, MODE_VAR: "compile"}
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, root, str(req_r), str(rep_w)],
                pass_fds=(req_r, rep_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL, env=env,
            )  # fmt: skip
        except BaseException:
            os.close(req_w)
            os.close(rep_r)
            raise
        finally:
            os.close(req_r)
            os.close(rep_w)
        self._send = Connection(req_w, readable=False)
        self._recv = Connection(rep_r, writable=False)
        self.done: set[int] = set()
        self._count = threading.Lock()
        self.asked = self.batch = 0  # requests sent, and those of the batch being compiled
        self.batch_start: float | None = None  # when the batch's first request was sent
        self.alive = True
        threading.Thread(target=self._read, name="fmpc_shield-compile-server", daemon=True).start()

    def ask(self, number: int, module: str, qualname: str, sig: tuple[Any, ...]) -> bool:
        """Send a request; False if the server is gone."""
        with self._count:  # counted first: the reply may be read before send returns
            if self.batch_start is None:
                self.batch_start, self.batch = time.perf_counter(), 0
            self.asked += 1
            self.batch += 1
        try:
            self._send.send((number, module, qualname, sig))
        except (OSError, ValueError):
            self.alive = False
            return False
        return True

    def _read(self) -> None:
        try:
            while True:
                number, error = self._recv.recv()
                if error is not None:
                    _log.warning("the compile server could not compile a kernel (%s); it is "
                                 "compiled in this process instead", error)  # fmt: skip
                self.done.add(number)  # done or failed: the next call compiles or loads it here
                with self._count:
                    if len(self.done) == self.asked and self.batch_start is not None:
                        _log.info("the compile server compiled %d kernel signatures in %.1f s; "
                                  "they load from the cache from now on", self.batch,
                                  time.perf_counter() - self.batch_start)  # fmt: skip
                        self.batch_start = None
        except (EOFError, OSError):
            pass
        self.alive = False
        code = self.proc.wait()
        if code != 0:
            _log.warning("the compile server (pid %d) exited with code %d; kernels compile in "
                         "this process from now on", self.proc.pid, code)  # fmt: skip


class _Tiers:
    """The process's tiering: its mode, its server and the requests sent to it."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A fresh state (a forked child's: the parent's server and requests are not its)."""
        self.mode = _read_mode()
        self.local = _Depth()
        self.lock = threading.Lock()
        self.server: _Server | None = None
        self.failed = False  # the server could not start or died: compile here from now on
        self.requests: dict[tuple[int, tuple[Any, ...]], tuple[int, _Server]] = {}

    def ready(self, dispatcher: TieredDispatcher, sig: tuple[Any, ...]) -> bool:
        """True if ``dispatcher`` should compile or load ``sig`` now (numba's way); False if it
        runs as Python while the server compiles it (asked here, once)."""
        with self.lock:
            key = (id(dispatcher), sig)
            asked = self.requests.get(key)
            if asked is not None:
                number, server = asked
                return number in server.done or not server.alive
            if self.failed:
                return True
            if self.server is None or not self.server.alive:
                code = None if self.server is None else self.server.proc.poll()
                if code not in (None, 0):
                    self.failed = True
                    return True
                try:
                    self.server = _Server()
                except (OSError, ValueError, TypeError, subprocess.SubprocessError) as exc:
                    # no interpreter to start (embedded), no pass_fds (Windows), no processes
                    _log.warning("no compile server (%s); kernels compile in this process", exc)
                    self.failed = True
                    return True
                _log.info("kernels run as Python until a compile server (pid %d) has compiled "
                          "them into the cache (%s=compile compiles them in this process)",
                          self.server.proc.pid, MODE_VAR)  # fmt: skip
            number = len(self.requests)
            fn = dispatcher.py_func
            if not self.server.ask(number, fn.__module__, fn.__qualname__, sig):
                return True
            self.requests[key] = (number, self.server)
            return False


_TIERS = _Tiers()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_TIERS.reset)


def mode() -> str:
    """This process's mode (``FMPC_SHIELD_JIT``): one of ``MODES``."""
    return _TIERS.mode


@contextlib.contextmanager
def compiling() -> Iterator[None]:
    """In this thread, kernels compile (or load) in the process whatever the mode: what
    ``python -m fmpc_shield warmup`` runs under."""
    local = _TIERS.local
    before, local.compile_here = local.compile_here, True
    try:
        yield
    finally:
        local.compile_here = before


def server_pid() -> int | None:
    """The pid of this process's compile server, if one was started (running or not)."""
    server = _TIERS.server
    return None if server is None else server.proc.pid


class TieredDispatcher(CPUDispatcher):
    """numba's CPU dispatcher, whose calls that miss run as Python while the server compiles
    (module docstring). numba's C dispatcher calls ``_compile_for_args`` when no compiled
    overload matches the arguments and calls what it returns; the rest is numba's."""

    def _servable(self) -> bool:
        fn = self.py_func
        return (_TIERS.mode == "tiered" and not _TIERS.local.compile_here
                and not isinstance(self._cache, NullCache)
                and fn.__module__.startswith("fmpc_shield")
                and "<locals>" not in fn.__qualname__)  # fmt: skip

    def _compile_for_args(self, *args: Any, **kws: Any) -> Callable[..., Any]:
        if _TIERS.local.depth or _TIERS.mode == "interpret":  # in an interpreted kernel
            return self._interpreted
        if self._servable():
            sig = types_of(self, args)
            if (id(self), sig) not in _TIERS.requests:  # its first call so: the cache first
                loaded = self._load(sig)
                if loaded is not None:
                    return loaded
            if not _TIERS.ready(self, sig):
                return self._interpreted
        return super()._compile_for_args(*args, **kws)

    def _load(self, sig: tuple[Any, ...]) -> Callable[..., Any] | None:
        """``sig``'s machine code from the cache, or None: the cache half of numba's
        ``Dispatcher.compile`` (which would compile on a miss)."""
        with global_compiler_lock:
            if (existing := self.overloads.get(sig)) is not None:
                return existing.entry_point
            cres = self._cache.load_overload(sig, self.targetctx)
            if cres is None:
                return None
            self._cache_hits[sig] += 1
            self.targetctx.insert_user_function(cres.entry_point, cres.fndesc, [cres.library])
            self.add_overload(cres)
            return cres.entry_point

    def python(self) -> Callable[..., Any]:
        """The kernel's source as the tiers run it: ``py_func`` reading ``_MATH`` for ``math``
        (made once)."""
        fn = self.__dict__.get("_python")
        if fn is None:
            py = self.py_func
            fn = py
            if py.__globals__.get("math") is math:  # a snapshot: kernels read only constants
                fn = types.FunctionType(py.__code__, {**py.__globals__, "math": _MATH},
                                        py.__name__, py.__defaults__, py.__closure__)  # fmt: skip
                fn.__kwdefaults__ = py.__kwdefaults__
            self.__dict__["_python"] = fn
        return fn

    def _interpreted(self, *args: Any) -> Any:
        args = tuple(a.value if type(a) is OmittedArg else a for a in args)
        local = _TIERS.local
        if local.depth:
            return self.python()(*args)
        local.depth = 1
        try:
            with np.errstate(all="ignore"):
                return self.python()(*args)
        finally:
            local.depth = 0


def types_of(dispatcher: CPUDispatcher, args: tuple[Any, ...]) -> tuple[Any, ...]:
    """numba's argument types of a call, as its ``_compile_for_args`` computes them."""
    from numba.core import types as nb_types

    return tuple(nb_types.Omitted(a.value) if isinstance(a, OmittedArg)
                 else dispatcher.typeof_pyval(a) for a in args)  # fmt: skip


def serve(requests: Connection, replies: Connection, idle_s: float = IDLE_S) -> None:
    """The compile server's loop: compile each requested kernel signature into the cache and
    reply ``(number, None)``, or ``(number, error)``; return after ``idle_s`` seconds without a
    request or when the requesting process has closed its end."""
    import importlib

    while requests.poll(idle_s):
        try:
            number, module, qualname, sig = requests.recv()
        except EOFError:
            return
        try:
            dispatcher = importlib.import_module(module)
            for part in qualname.split("."):
                dispatcher = getattr(dispatcher, part)
            dispatcher.compile(sig)
            error = None
        except Exception as exc:  # reported to the process that asked, which compiles it itself
            error = f"{module}.{qualname}{sig}: {type(exc).__name__}: {exc}"
        with contextlib.suppress(OSError):  # the asker has exited: finish its requests anyway
            replies.send((number, error))


def _serve_main(argv: list[str]) -> None:
    """The server process's entry (``_BOOT``): ``argv`` the request and reply pipes' ends."""
    with contextlib.suppress(KeyboardInterrupt):
        requests = Connection(int(argv[0]), writable=False)
        serve(requests, Connection(int(argv[1]), readable=False))
