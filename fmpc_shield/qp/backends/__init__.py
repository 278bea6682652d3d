"""QP solver backends, registered by name: the one place a solver is plugged in.

Each backend is a ``QPBackend`` (``fmpc_shield.qp.backends.base``) in a module of its own that
owns the QP form it solves. A name maps to ``"module:Class"`` and the package the module needs;
the module is imported only when the backend is asked for, so a missing optional solver never
breaks ``import fmpc_shield``: ``available_backends()`` leaves it out, and ``make_backend``
raises an ``ImportError`` naming the package to install.

* ``"daqp"``: DAQP, a dense dual active-set solver, cold on the condensed form
  (``fmpc_shield.qp.condensed``) every call, with PIQP behind it for exits other than optimal
  or infeasible and for input sets with no parallelepiped form. The FMPC filters' default,
  installed with the core.
* ``"piqp"``: persistent PIQP on the reduced form (``fmpc_shield.qp.reduced``), set up once per
  layout and updated in place; dense PIQP for small QPs. ECBF's default, installed with the core.
* ``"qpsolvers"``: any ``qpsolvers`` solver on the row form (``fmpc_shield.qp.sparse``), named
  by the option ``solver`` (default ``"piqp"``), e.g. ``make_backend("qpsolvers",
  solver="clarabel")``.

The filters call every backend, registered or a user's ``QPBackend``, through
``solve_mpc_checked`` / ``solve_qp_checked`` (``boundary``): an exception, or a "solved" answer
that is malformed or breaks the QP's rows, becomes an unsolved step with status
``"fault: ..."``.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.qp.backends.base import QPBackend, QPOutcome, StandardQP
from fmpc_shield.qp.backends.boundary import solve_mpc_checked, solve_qp_checked

__all__ = [
    "BACKENDS",
    "BackendEntry",
    "BackendRegistry",
    "QPBackend",
    "QPOutcome",
    "StandardQP",
    "available_backends",
    "backend_from",
    "make_backend",
    "solve_mpc_checked",
    "solve_qp_checked",
]


@dataclass(frozen=True)
class BackendEntry:
    """Where a backend lives: ``target`` ``"module:Class"``, importable once ``package`` (an
    import name) is installed, from the pip distribution ``pip``."""

    target: str
    package: str
    pip: str


@dataclass(frozen=True)
class BackendRegistry:
    """Backend names and where their classes live (see the module docstring)."""

    entries: Mapping[str, BackendEntry]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.entries)

    def available(self) -> tuple[str, ...]:
        """The names whose package is installed (nothing is imported)."""
        return tuple(
            name
            for name, entry in self.entries.items()
            if importlib.util.find_spec(entry.package) is not None
        )

    def backend_class(self, name: str) -> type[QPBackend]:
        """The class registered as ``name``, imported now.

        Raises:
            ValueError: no backend has that name.
            ImportError: the backend's package is not installed (the message names it).
        """
        entry = self.entries.get(name) if isinstance(name, str) else None
        if entry is None:
            raise InvalidArgumentError(
                f"solver must be a backend name {self.names} or a QPBackend, got {name!r}"
            )
        if importlib.util.find_spec(entry.package) is None:
            raise ImportError(
                f"the {name!r} backend needs the package {entry.pip!r}: pip install {entry.pip}"
            )
        module, _, cls = entry.target.partition(":")
        return getattr(importlib.import_module(module), cls)

    def make(self, name: str, **options: Any) -> QPBackend:
        """A new backend ``name`` with ``options`` (its settings)."""
        return self.backend_class(name)(**options)


#: The backends of the filters.
BACKENDS = BackendRegistry(
    {
        "daqp": BackendEntry("fmpc_shield.qp.backends.daqp:DAQPBackend", "daqp", "daqp"),
        "piqp": BackendEntry("fmpc_shield.qp.backends.piqp:PIQPBackend", "piqp", "piqp"),
        "qpsolvers": BackendEntry(
            "fmpc_shield.qp.backends.qpsolvers:QPSolversBackend", "qpsolvers", "qpsolvers"
        ),
    }
)


def available_backends() -> tuple[str, ...]:
    """The registered backends whose package is installed."""
    return BACKENDS.available()


def make_backend(name: str, **options: Any) -> QPBackend:
    """A new backend ``name`` (see the module docstring) with ``options``."""
    return BACKENDS.make(name, **options)


def backend_from(
    solver: str | QPBackend,
    solver_options: Mapping[str, Any] | None,
    registry: BackendRegistry = BACKENDS,
) -> QPBackend:
    """A filter's ``solver`` / ``solver_options`` arguments as a backend.

    ``solver`` is a registered name (made with ``solver_options`` as its settings) or a
    ``QPBackend`` (then ``solver_options`` must be None). Errors name the argument.
    """
    if isinstance(solver, QPBackend):
        if solver_options is not None:
            raise ArgumentTypeError(
                "solver_options must be None when solver is a QPBackend instance"
            )
        return solver
    if solver_options is not None and not isinstance(solver_options, Mapping):
        raise ArgumentTypeError(
            f"solver_options must be a mapping or None, got {type(solver_options).__name__}"
        )
    cls = registry.backend_class(solver)
    try:
        return cls(**dict(solver_options or {}))
    except (TypeError, ValueError) as exc:  # a setting refused, named as an argument of ours
        error = ArgumentTypeError if isinstance(exc, TypeError) else InvalidArgumentError
        raise error(f"solver_options: {exc}") from None
