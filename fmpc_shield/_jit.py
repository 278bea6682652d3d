"""The compiled kernels' decorator: numba's ``njit``, cached on disk, for any install.

Every compiled kernel of the hot path (``fmpc_shield.safe_set.quadratic_contacts``,
``fmpc_shield.qp.reach``, ``fmpc_shield.qp.pruning``, ``fmpc_shield.qp.condensed``,
``fmpc_shield.barriers.ellipse_distance``, ``fmpc_shield.certificates.circles``, the
quadrotor's ``fmpc_shield.models.quadrotor_maps`` and ``quadrotor_inner_loop``) is declared
with ``@kernel``: ``numba.njit(cache=True)``, so that a process after the first loads the
machine code instead of compiling it (``docs/bench/bench.md`` has the compile and load times).
There is one implementation of each kernel and no pure-numpy twin.

Where the cache goes, first that applies:

1. ``NUMBA_CACHE_DIR`` when it is set (numba's own setting);
2. the ``__pycache__`` folder beside the module, when it is writable (an editable or
   user-owned install);
3. the user's cache folder (``$XDG_CACHE_HOME/numba``, else ``~/.cache/numba``), when
   the package folder is read-only (a system-wide install);
4. ``fmpc_shield-numba-<user>`` in the temporary folder, when neither is writable;

and if none is writable the kernels are compiled in each process, uncached (a ``RuntimeWarning``
says so). Numba picks 1-3 itself; 4 and the last resort are this module's.
"""

from __future__ import annotations

import getpass
import os
import tempfile
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import numba
from numba.core import config as numba_config

__all__ = ["kernel"]

F = TypeVar("F", bound=Callable[..., Any])


def _temporary_cache_dir() -> str | None:
    """A writable folder for the cache in the temporary folder, or None."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no user name (e.g. an unnamed uid in a container)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    path = os.path.join(tempfile.gettempdir(), f"fmpc_shield-numba-{user}")
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return None
    return path


def kernel(fn: F) -> F:
    """``fn`` compiled by ``numba.njit`` in nopython mode, cached on disk (module docstring)."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # numba found no writable cache folder for fn's module
        pass
    path = _temporary_cache_dir()
    if path is not None and not numba_config.CACHE_DIR:
        numba_config.CACHE_DIR = path  # numba reads it when a kernel is declared
        try:
            return numba.njit(cache=True)(fn)
        except RuntimeError:
            pass
    warnings.warn(
        f"fmpc_shield: no writable folder for numba's cache; {fn.__qualname__} is compiled "
        "in every process (set NUMBA_CACHE_DIR to a writable folder)",
        RuntimeWarning,
        stacklevel=2,
    )
    return numba.njit(cache=False)(fn)
