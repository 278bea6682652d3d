"""The safety shield: a filter (FMPC-CBF or ECBF) followed by the backup gatekeeper.

This is the whole per-step pipeline that ``FMPCShield`` (the Gymnasium wrapper) calls; it
imports no gymnasium, so it can run inside any control loop, for any ``FlatSystem``::

    u_nominal --check, clip--> filter (psi, QP, psi^-1, clip) --> gatekeeper --> u

The filter decides *how* to stay safe (the paper's method); the gatekeeper
(``fmpc_shield.certificates.gatekeeper``) guarantees it with the model's backup policy: it
commits the filter's plan and a backup when certified, else flies the trajectory committed
last (``docs/design/safety.md``). ``certify=False`` runs the filter bare (an ablation).

``Shield.step`` validates its arguments once (the state's angles wrapped, its range checked:
``FlatSystem.checked_state``), clips ``u_nominal`` into the input box and then calls only
trusted stages: the filter's ``filter_unchecked`` and ``Gatekeeper.step_unchecked``. The
FMPC-CBF filter returns inputs inside the box (``psi^-1`` and every fallback clipped), which
go to the gatekeeper as they are; the input of another filter is clipped first (ECBF's
``INFEASIBLE_ZERO`` leaves the box on purpose). ``Shield.step_nominal_unchecked`` is the same
step for a nominal input its caller has checked and clipped (``FMPCShield``'s).

The keyword arguments of ``Shield`` after ``model`` and ``dt`` are the shield's options, declared
once: ``SHIELD_OPTIONS`` derives them from its signature, and ``FMPCShield`` and the shielded
Gymnasium ids take and forward the same keywords (``shield_options`` checks them).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from time import perf_counter
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    default_backup,
    default_clearance,
    named_backup,
)
from fmpc_shield.certificates.gatekeeper import Gatekeeper, GateResult
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.ecbf import ECBF
from fmpc_shield.filters.fmpc import FILTER_WEIGHTS, FMPCCBF
from fmpc_shield.filters.protocol import SafetyFilter
from fmpc_shield.filters.result import FilterResult, FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.flat import FlatSystem

__all__ = [
    "DEFAULT_MARGIN",
    "DEFAULT_WEIGHTS",
    "FILTERS",
    "SHIELD_OPTIONS",
    "Shield",
    "ShieldResult",
    "shield_options",
]

Array = NDArray[np.float64]

#: Filter names accepted by ``Shield`` (and ``FMPCShield``).
FILTERS = ("fmpc_cbf", "ecbf")
#: Margin (m) of the default backup policy.
DEFAULT_MARGIN = 0.2
#: The FMPC-CBF objective weights a shield uses unless told otherwise: minimal intervention
#: (the paper's weights make the filter drive: ``fmpc_shield.filters.fmpc.FILTER_WEIGHTS``).
DEFAULT_WEIGHTS = "minimal"
#: The class of each named filter (its keyword arguments are the valid ``filter_options``).
_FILTER_CLASSES = {"fmpc_cbf": FMPCCBF, "ecbf": ECBF}
#: ``filter_options`` the shield sets itself, and why.
_RESERVED_OPTIONS = {
    "dt": "the shield passes its own dt (the environment's control period) to the filter",
    "backup": "the shield passes its backup policy to the filter (give it as Shield(backup=...))",
}


@dataclass(frozen=True)
class ShieldResult:
    """One shield step.

    Attributes:
        u: the input sent to the plant (always inside the input box).
        u_nominal: the nominal input asked for (clipped into the box).
        filter_result: what the filter returned (its own status, slack, plan, timings).
        gate: the gatekeeper's decision, or None when ``certify=False``.
        correction: ``|u - u_nominal|`` in the input's own units.
        step_ms: wall time of the whole shield step (ms).
        next_state: ``GateResult.next_state`` (the state after holding ``u``), or None.
    """

    u: Array
    u_nominal: Array
    filter_result: FilterResult
    gate: GateResult | None
    correction: float
    step_ms: float
    next_state: Array | None = None

    @property
    def backup_used(self) -> bool:
        """True when the gatekeeper overrode the filter with a backup maneuver."""
        return self.gate is not None and self.gate.backup_used

    @property
    def certified(self) -> bool:
        """True when the state had a certified backup (always True without a gate)."""
        return self.gate is None or self.gate.certified

    @property
    def status(self) -> FilterStatus:
        return self.filter_result.status


def _filter_name(filter: object, model: FlatSystem, weights: object) -> str | None:
    """The name of a named filter (None for an instance), checked with the weights."""
    name: str | None = None
    if isinstance(filter, str):
        if filter not in FILTERS:
            raise InvalidArgumentError(f"filter must be one of {FILTERS}, got {filter!r}")
        name = filter
    elif not isinstance(filter, SafetyFilter):
        raise ArgumentTypeError(
            f"filter must be one of {FILTERS} or a SafetyFilter (model, filter, "
            f"filter_unchecked, reset), got {filter!r}"
        )
    elif filter.model != model:
        raise InvalidArgumentError(
            f"the filter instance is for {filter.model!r}, not the shield's model {model!r}"
        )
    if name == "ecbf" and not isinstance(model, Ackermann):
        raise InvalidArgumentError(
            f"filter='ecbf' exists only for the Ackermann car, not a {type(model).__name__} "
            "model: use filter='fmpc_cbf' or pass a safety filter instance"
        )
    if weights is None:
        return name
    if not isinstance(weights, str) or weights not in FILTER_WEIGHTS:
        raise InvalidArgumentError(
            f"weights must be None or one of {tuple(FILTER_WEIGHTS)}, got {weights!r}"
        )
    if name != "fmpc_cbf":
        what = "the ecbf filter has" if name == "ecbf" else "a filter instance has"
        raise InvalidArgumentError(
            f"weights={weights!r} names FMPC-CBF objective weights; {what} its own "
            "objective: leave weights=None"
        )
    return name


def _filter_options(name: str | None, filter_options: object) -> dict[str, Any]:
    """``filter_options`` checked against the named filter's keyword arguments."""
    if filter_options is None:
        return {}
    if not isinstance(filter_options, Mapping):
        raise ArgumentTypeError(
            f"filter_options must be a mapping or None, got {type(filter_options).__name__}"
        )
    options = dict(filter_options)
    if options and name is None:
        raise InvalidArgumentError(
            "filter_options configure a named filter; a filter instance is used as given"
        )
    for key, why in _RESERVED_OPTIONS.items():
        if key in options:
            raise InvalidArgumentError(f"filter_options must not contain {key!r}: {why}")
    if name is not None:
        params = inspect.signature(_FILTER_CLASSES[name]).parameters
        valid = [k for k in params if k != "model" and k not in _RESERVED_OPTIONS]
        unknown = [k for k in options if k not in valid]
        if unknown:
            raise InvalidArgumentError(
                f"filter_options has unknown key(s) {unknown} for filter={name!r}; "
                f"valid keys: {valid}"
            )
    return options


class Shield:
    """Filter plus gatekeeper for one flat plant.

    Args:
        model: the plant, any ``FlatSystem``.
        dt: control period (s), ``> 0``.
        filter: ``"fmpc_cbf"`` (the paper's FMPC-CBF, eq. 11), ``"ecbf"`` (the baseline, for the
            Ackermann car only), or a ``SafetyFilter`` instance for ``model``, used as given
            (built for this ``dt``; the shield calls its ``filter_unchecked`` and ``reset``).
        backup: the backup policy the gatekeeper certifies with (and the FMPC-CBF filter
            falls back to); default ``default_backup(model, dt=dt, margin=margin)`` (the car:
            ``BackupArcs``, committed trajectories; the point mass: ``BrakingBackup``); or the
            name of a family of the model's (``named_backup``: the car's ``"arcs"`` and
            ``"circles"``, the one-step gate's two rings).
        certify: run the gatekeeper after the filter.
        margin: clearance (m) of the default backup, ``>= 0``; None means ``DEFAULT_MARGIN``
            (0.2 m), or the given backup's own margin (a number must then equal it). With
            ``certify=True`` it must be ``>= backup.step_deviation(dt)`` (0 for committed
            trajectories; the car's one-step gate: 9 mm at the paper's dt; safety.md).
        weights: objective weights of the FMPC-CBF filter, a key of
            ``fmpc_shield.filters.fmpc.FILTER_WEIGHTS``: ``"minimal"`` (minimal intervention, what
            ``DEFAULT_WEIGHTS`` and None give) or ``"paper"`` (the paper's Section V).
            ``eta``/``eps`` in ``filter_options`` override them. ECBF and a filter instance
            have their own objectives and take only None.
        filter_options: keyword arguments for a named filter (e.g. ``horizon``, ``beta``,
            ``solver``); not ``dt`` or ``backup``, which the shield passes itself. The
            FMPC-CBF filter's ``clearance`` defaults to ``default_clearance(model, margin)``
            (``fmpc_shield.certificates.backup``: 0 for the car and the point mass, 1.5 margins for
            the quadrotor, whose braking sweeps ahead of it).

    The arguments after ``model`` and ``dt`` are the shield's options (``SHIELD_OPTIONS``).

    Raises:
        ValueError: among the argument checks, a margin below ``backup.step_deviation(dt)``
            with ``certify=True`` (the message gives the bound and the largest ``dt`` the
            margin allows), or an unknown ``filter_options`` key (the message lists the
            filter's keys).
    """

    def __init__(
        self,
        model: FlatSystem,
        dt: float,
        filter: str | SafetyFilter = "fmpc_cbf",
        backup: BackupPolicy | str | None = None,
        certify: bool = True,
        margin: float | None = None,
        weights: str | None = None,
        filter_options: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(model, FlatSystem):
            raise ArgumentTypeError(f"model must be a FlatSystem, got {type(model).__name__}")
        if not isinstance(certify, bool):
            raise ArgumentTypeError(f"certify must be a bool, got {certify!r}")
        name = _filter_name(filter, model, weights)
        options = _filter_options(name, filter_options)
        self.model = model
        self.dt = positive_float(dt, "dt")
        self.backup = self._backup(model, backup, margin)
        self.margin = float(self.backup.margin)
        self.certify = certify
        #: The FMPC-CBF objective weights in use (None for another filter).
        self.weights = (weights or DEFAULT_WEIGHTS) if name == "fmpc_cbf" else None
        #: The filter's name in ``FILTERS``, or the class name of a filter instance.
        self.filter_name = type(filter).__name__ if name is None else name
        if name == "fmpc_cbf":
            clearance = default_clearance(model, self.margin)
            options = {**FILTER_WEIGHTS[self.weights], "clearance": clearance, **options}
            self.filter = FMPCCBF(model, dt=self.dt, backup=self.backup, **options)
        elif name == "ecbf":
            self.filter = ECBF(model, **options)
        else:
            self.filter = filter
        # the FMPC-CBF filter's inputs are inside the box; another filter's are clipped (step)
        self._clip_filtered = name != "fmpc_cbf"
        self.gatekeeper = Gatekeeper(model, self.backup, self.dt) if certify else None

    def _backup(
        self, model: FlatSystem, backup: BackupPolicy | str | None, margin: float | None
    ) -> BackupPolicy:
        if backup is None or isinstance(backup, str):
            m = DEFAULT_MARGIN if margin is None else nonnegative_float(margin, "margin")
            make = default_backup if backup is None else partial(named_backup, name=backup)
            return make(model, dt=self.dt, margin=m)
        if not isinstance(backup, BackupPolicy):
            raise ArgumentTypeError(
                "backup must implement BackupPolicy (num_options, margin, clearance, certify, "
                f"best_option, command), got {type(backup).__name__}"
            )
        if margin is not None and nonnegative_float(margin, "margin") != backup.margin:
            raise InvalidArgumentError(
                f"margin={margin} differs from the given backup's margin {backup.margin}: "
                "pass one of them (the backup carries its margin)"
            )
        return backup

    def reset(self) -> None:
        """Forget per-episode state (the filter's stored plan, the backup being flown)."""
        self.filter.reset()
        if self.gatekeeper is not None:
            self.gatekeeper.reset()

    def step(
        self,
        x: ArrayLike,
        u_nominal: ArrayLike,
        barriers: Sequence[Barrier],
        certification_barriers: Sequence[Barrier] | None = None,
    ) -> ShieldResult:
        """Filter ``u_nominal`` at state ``x``.

        Args:
            x: physical state, finite real, shape ``(model.state_dim,)``, in the model's range
                (``FlatSystem.checked_state``: the car's speed in ``state_speed_range``, the
                quadrotor in its flight envelope); its angles wrapped first (the car's heading
                into ``[-pi, pi]``): the result, ``next_state`` included, is the wrapped state's.
            u_nominal: the input asked for, finite real, shape ``(model.input_dim,)``
                (clipped into the box first).
            barriers: the barriers now (the filter's safe set is built from them).
            certification_barriers: the regions the barriers can occupy from now on (the
                envelopes of moving barriers); defaults to ``barriers``.

        Raises:
            TypeError: an argument is not real numbers, or not a sequence of ``Barrier``.
            ValueError: a wrong shape, a NaN or infinite entry, or ``x`` out of the model's
                range (the message states the range and why).
        """
        start = perf_counter()
        model = self.model
        x = model.checked_state(finite_array(x, "x", shape=(model.state_dim,)))
        u_nom = model.clip_input(finite_array(u_nominal, "u_nominal", shape=(model.input_dim,)))
        return self._step(x, u_nom, barriers, certification_barriers, start)

    def step_nominal_unchecked(
        self,
        x: ArrayLike,
        u_nominal: NDArray[np.float64],
        barriers: Sequence[Barrier],
        certification_barriers: Sequence[Barrier] | None = None,
    ) -> ShieldResult:
        """``step`` with a trusted ``u_nominal``: a float64 array of shape
        ``(model.input_dim,)``, finite, inside the input box, used as it is (no check, no clip).

        What ``FMPCShield`` calls with the input of the agent's action, which it has checked and
        clipped once; ``x`` is checked finite but not wrapped or range-checked (the plant's reset
        did that and its steps keep the range), the barriers as in ``step``.
        """
        start = perf_counter()
        x = finite_array(x, "x", shape=(self.model.state_dim,))
        return self._step(x, u_nominal, barriers, certification_barriers, start)

    def _step(
        self,
        x: NDArray[np.float64],
        u_nom: NDArray[np.float64],
        barriers: Iterable[Barrier],
        certification_barriers: Sequence[Barrier] | None,
        start: float,
    ) -> ShieldResult:
        """The step with ``x`` and ``u_nom`` checked (``u_nom`` inside the box)."""
        barriers = barrier_tuple(barriers)
        result = self.filter.filter_unchecked(x, u_nom, barriers)
        u = self.model.clip_input(result.u) if self._clip_filtered else result.u
        gate = None
        if self.gatekeeper is not None:
            cert = certification_barriers
            if cert is not None and cert is not barriers:
                cert = barrier_tuple(cert, "certification_barriers", allow_timed=True)
            fresh = result.status is FilterStatus.OPTIMAL and result.v_plan is not None
            plan = (result.z_plan, result.v_plan) if fresh else None
            gate = self.gatekeeper.step_unchecked(x, u, barriers if cert is None else cert, plan)  # type: ignore[arg-type]
            u = gate.u
        d = u - u_nom
        return ShieldResult(
            u=u,
            u_nominal=u_nom,
            filter_result=result,
            gate=gate,
            correction=math.sqrt(float(d.dot(d))),  # np.linalg.norm's sum, without its calls
            step_ms=1e3 * (perf_counter() - start),
            next_state=None if gate is None else gate.next_state,
        )


#: The shield's options, declared once by ``Shield``'s signature: its keyword arguments after
#: ``model`` and ``dt``, each with its default (``FMPCShield`` and the shielded ids forward them).
SHIELD_OPTIONS: Mapping[str, Any] = MappingProxyType(
    {k: p.default for k, p in list(inspect.signature(Shield).parameters.items())[2:]}
)


def shield_options(
    options: Mapping[str, Any], who: str, also: Sequence[str] = ()
) -> dict[str, Any]:
    """``options`` checked to be keywords of ``SHIELD_OPTIONS`` (or of ``also``), as a dict.

    Args:
        options: the keyword arguments ``who`` received for the shield.
        who: the callable that received them, for the message.
        also: ``who``'s own keywords, allowed too (and listed first in the message).

    Raises:
        ArgumentTypeError: an unknown keyword (a ``TypeError``, as Python's own): the message
            names it and lists the allowed ones; ``model`` and ``dt`` come from the environment.
    """
    unknown = [k for k in options if k not in SHIELD_OPTIONS and k not in also]
    if unknown:
        allowed = ", ".join([*also, *SHIELD_OPTIONS])
        plant = [k for k in unknown if k in ("model", "dt")]
        hint = f" ({' and '.join(plant)}: the environment's own, not an option)" if plant else ""
        raise ArgumentTypeError(
            f"{who} got unknown keyword argument(s) {unknown}{hint}; allowed: {allowed}"
        )
    return dict(options)
