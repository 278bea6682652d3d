"""What the compiled kernels' compiles cost a process, said in one log line per batch.

``fmpc_shield._jit.kernel`` hands every kernel it declares to ``watch``. numba broadcasts a
``"numba:compile"`` event around each compile (``numba.core.event``; none for a load from the
cache), and the listener here counts and times those of the watched kernels: a kernel's compile
that compiles the kernels it calls is one compile in time and several in count. A batch is the
compiles with less than ``QUIET_S`` seconds between them (a first step's dozens of compiles,
separated by the milliseconds of Python between its kernels); a daemon timer logs it when the
pause has passed, or ``flush`` at once (``python -m fmpc_shield warmup``), or the exit::

    compiled 52 kernels in 54.0 s into /tmp/nb/fmpc_shield-70520d58e713edc9 (cache was empty)

(logger ``fmpc_shield._jit``, level INFO, nothing printed). "cache was empty": no kernel of
this process was loaded from the cache; otherwise the line says how many were. A process that
loads every kernel writes no line. Registering a listener changes nothing of numba's; other
libraries' compiles are not counted.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

from numba.core import event as numba_event

__all__ = ["QUIET_S", "cache_location", "flush", "kernel_stats", "watch"]

#: Seconds without a compile of a watched kernel after which the batch is logged.
QUIET_S = 1.0
#: The prefix of a cache key's folder (``fmpc_shield._jit``).
_PREFIX = "fmpc_shield-"
_log = logging.getLogger("fmpc_shield._jit")
#: Every kernel declared in this process, in the order of declaration.
_KERNELS: list[Any] = []
_IDS: set[int] = set()


def watch(dispatcher: Any) -> None:
    """Count and log the compiles of ``dispatcher`` (a numba ``Dispatcher``)."""
    _KERNELS.append(dispatcher)
    _IDS.add(id(dispatcher))


def _key_folder(path: Path) -> Path:
    """The ``fmpc_shield-<key>`` folder holding ``path`` (``path`` itself if none does)."""
    return next((p for p in (path, *path.parents) if p.name.startswith(_PREFIX)), path)


def _where(paths: set[Path]) -> str:
    """The key's folder of ``paths``; where there are several (``__pycache__`` beside each
    kernel module), their number and the folder they are all in."""
    folders = {_key_folder(p) for p in paths}
    if len(folders) == 1:
        return str(folders.pop())
    common = os.path.commonpath([str(p) for p in folders])
    name = next(iter(folders)).name
    return f"{len(folders)} __pycache__/{name} folders under {common}"


class _Listener(numba_event.Listener):
    """The watched kernels' compiles since the last line: their count, the seconds of the
    outermost ones, the cache folders they went to."""

    def __init__(self) -> None:
        self.after_fork()

    def after_fork(self) -> None:
        """A fresh state (also in a forked child: no timer thread there)."""
        self._lock = threading.RLock()
        self._depth = 0  # watched kernels compiling, nested
        self._started = 0.0
        self._timer: threading.Timer | None = None
        self._kernels, self._seconds = 0, 0.0
        self._paths: set[Path] = set()
        self._uncached = False

    def on_start(self, event: numba_event.Event) -> None:
        if id(event.data["dispatcher"]) not in _IDS:
            return
        with self._lock:
            if self._depth == 0:
                self._started = time.perf_counter()
                if self._timer is not None:
                    self._timer.cancel()
            self._depth += 1

    def on_end(self, event: numba_event.Event) -> None:
        dispatcher = event.data["dispatcher"]
        if id(dispatcher) not in _IDS:
            return
        with self._lock:
            self._depth -= 1
            self._kernels += 1
            path = getattr(dispatcher._cache, "_cache_path", None)
            if path is None:
                self._uncached = True
            else:
                self._paths.add(Path(path))
            if self._depth == 0:
                self._seconds += time.perf_counter() - self._started
                self._timer = threading.Timer(QUIET_S, self.flush)
                self._timer.daemon = True
                self._timer.start()

    def flush(self) -> str | None:
        """Log the compiles since the last line; the line, or None when there were none (or a
        compile is under way: its end logs)."""
        with self._lock:
            if self._depth or not self._kernels:
                return None
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            n, loaded = self._kernels, kernel_stats()["loaded"]
            where = f"into {_where(self._paths)}" if self._paths else "uncached"
            if self._uncached and self._paths:
                where += " (some uncached)"
            state = "cache was empty" if not loaded else f"{loaded} loaded from the cache"
            line = f"compiled {n} kernel{'s' * (n != 1)} in {self._seconds:.1f} s {where} ({state})"
            self._kernels, self._seconds, self._paths, self._uncached = 0, 0.0, set(), False
        _log.info(line)
        return line


_LISTENER = _Listener()
numba_event.register("numba:compile", _LISTENER)
atexit.register(_LISTENER.flush)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_LISTENER.after_fork)


def flush() -> str | None:
    """Log now the compiles not logged yet (rather than after the pause or at exit); the
    line, or None when nothing compiled since the last one."""
    return _LISTENER.flush()


def kernel_stats() -> dict[str, int]:
    """This process's kernels: ``declared``; ``compiled`` and ``loaded`` (from the cache), in
    signatures, as numba's dispatcher statistics count them; ``ready``, the kernels with at
    least one signature in memory."""
    compiled = loaded = ready = 0
    for dispatcher in list(_KERNELS):
        compiled += sum(list(dispatcher._cache_misses.values()))
        loaded += sum(list(dispatcher._cache_hits.values()))
        ready += bool(dispatcher.overloads)
    return {"declared": len(_KERNELS), "compiled": compiled, "loaded": loaded, "ready": ready}


def cache_location() -> Path | None:
    """Where this process's kernels are cached: the key's folder (``$NUMBA_CACHE_DIR``, the
    user's or the temporary one), or the folder that holds the key's ``__pycache__`` folders
    beside the kernel modules; None when no kernel has a cache."""
    folders = {_key_folder(Path(p)) for d in _KERNELS
               if (p := getattr(d._cache, "_cache_path", None)) is not None}  # fmt: skip
    if not folders:
        return None
    if len(folders) == 1:
        return folders.pop()
    return Path(os.path.commonpath([str(p) for p in folders]))


def describe_location() -> str:
    """``cache_location`` in words (the ``__pycache__`` layout named as such)."""
    folders = {_key_folder(Path(p)) for d in _KERNELS
               if (p := getattr(d._cache, "_cache_path", None)) is not None}  # fmt: skip
    return _where(folders) if folders else "nowhere (no writable folder)"
