"""Closed-loop simulation of a flat system under a controller or safety filter (Section V).

The plant is integrated by its own ``model.step`` with a zero-order hold on the input (exact in
closed form for the car and the point mass, ``docs/design/math.md`` section 1), the paper's
``dt = 0.05`` s by default. The controller is called once per step with the time
and the physical state and returns either a ``FilterResult`` (any filter of this package) or
a plain input array. The rollout records the states, the applied inputs, each step's filter
status and timings, and the original barriers ``h_j`` evaluated at every physical state, from
which it reports the safety and input-limit margins the paper's Fig. 4 and 5 show.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float, positive_int
from fmpc_shield.barriers import Barrier, MovingBarrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.result import FilterResult, FilterStatus, qp_solved
from fmpc_shield.models.flat import FlatSystem

__all__ = ["Controller", "Rollout", "barrier_values", "simulate"]

Array = NDArray[np.float64]

#: ``controller(t, x)`` returns a ``FilterResult`` or the physical input ``u`` to apply.
Controller = Callable[[float, Array], "FilterResult | ArrayLike"]


def _stats(values: Array) -> dict[str, float]:
    """``{median, p95}`` of ``values`` (nan when empty)."""
    if values.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


@dataclass(frozen=True)
class Rollout:
    """A closed-loop trajectory of ``T`` steps.

    Attributes:
        t: sample times (s), shape ``(T + 1,)``.
        x: physical states, shape ``(T + 1, n_x)``; ``x[k]`` is the state at ``t[k]``.
        u: applied inputs, shape ``(T, n_u)``; ``u[k]`` is held over ``[t[k], t[k+1])``.
        status: the filter status of each step (None where the controller gave a plain input).
        solver_status: the solver outcome of each step (None for a plain input).
        xi: the CBF slack of each step (nan where there is none), shape ``(T,)``.
        h: the original barriers ``h_j`` at every physical state, shape ``(T + 1, J)``.
        min_barrier: ``min_k min_j h_j(x_k)`` (``inf`` without barriers); ``>= 0`` is safe.
        input_violation_max: the largest excess of any applied input over the input box.
        reached_goal: whether the position came within ``goal_radius`` of the goal.
        time_to_goal_s: the first sample time within ``goal_radius`` (None if never, or no goal).
        infeasible_steps: steps whose QP was not solved (``result.qp_solved``).
        fallback_steps: steps that applied a backup input (``status.is_backup``).
        safe_set_ms, qp_ms: the filter's reported timings per step (0 for a plain input).
        step_ms: the wall time of each controller call (ms).
        goal: the goal position (m), or None.
        goal_radius: the goal tolerance (m).
        results: every step's ``FilterResult`` when kept (``keep_results=True``), else None.
    """

    t: Array
    x: Array
    u: Array
    status: tuple[FilterStatus | None, ...]
    solver_status: tuple[str | None, ...]
    xi: Array
    h: Array
    min_barrier: float
    input_violation_max: float
    reached_goal: bool
    time_to_goal_s: float | None
    infeasible_steps: int
    fallback_steps: int
    safe_set_ms: Array
    qp_ms: Array
    step_ms: Array
    goal: Array | None
    goal_radius: float
    results: tuple[FilterResult | None, ...] | None = None

    @property
    def steps(self) -> int:
        """Number of control steps ``T``."""
        return int(self.u.shape[0])

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary: outcome, margins, step counts and ``{median, p95}`` timings.

        ``min_barrier_each`` is the minimum over time of each barrier, in its own units (a
        circle's ``h`` is in m^2, a keep-in ellipse's is dimensionless).
        """
        return {
            "steps": self.steps,
            "reached_goal": bool(self.reached_goal),
            "time_to_goal_s": None if self.time_to_goal_s is None else float(self.time_to_goal_s),
            "min_barrier": float(self.min_barrier),
            "min_barrier_each": [float(v) for v in self.h.min(axis=0, initial=np.inf)],
            "input_violation_max": float(self.input_violation_max),
            "infeasible_steps": int(self.infeasible_steps),
            "fallback_steps": int(self.fallback_steps),
            "timing_ms": {
                "safe_set": _stats(self.safe_set_ms),
                "qp": _stats(self.qp_ms),
                "step": _stats(self.step_ms),
            },
        }


def barrier_values(
    model: FlatSystem, t: ArrayLike, x: ArrayLike, barriers: Sequence[Barrier | MovingBarrier]
) -> Array:
    """``h_j`` at the flat images of the physical states ``x`` (``(T, n_x)``) at times ``t``.

    A ``MovingBarrier`` is evaluated where it is at each time (``.at(t)``). Returns ``(T, J)``.
    """
    barriers = barrier_tuple(barriers, allow_moving=True)
    x = finite_array(x, "x", last_dim=model.state_dim)
    t = finite_array(t, "t", shape=(x.shape[0],))
    z = model.to_flat(x)
    out = np.empty((x.shape[0], len(barriers)))
    for j, b in enumerate(barriers):
        if isinstance(b, MovingBarrier):
            out[:, j] = [float(b.at(tk).h(zk)) for tk, zk in zip(t, z, strict=True)]
        else:
            out[:, j] = b.h(z)
    return out


def simulate(
    model: FlatSystem,
    x0: ArrayLike,
    controller: Controller,
    barriers: Sequence[Barrier | MovingBarrier],
    steps: int = 500,
    dt: float = 0.05,
    goal: ArrayLike | None = None,
    goal_radius: float = 2.0,
    progress: bool = False,
    *,
    keep_results: bool = False,
) -> Rollout:
    """Run ``controller`` in closed loop on ``model`` from ``x0`` for ``steps`` steps of ``dt``.

    Each step ``k``: ``out = controller(t_k, x_k)``; the applied input is ``out.u`` for a
    ``FilterResult`` or ``out`` itself otherwise; ``x_{k+1} = model.step(x_k, u_k, dt)`` (the
    input held). ``barriers`` are only evaluated (the controller holds its own), to report
    ``h_j`` at every physical state.

    Args:
        model: the plant.
        x0: initial physical state, shape ``(n_x,)``.
        controller: ``(t, x) -> FilterResult | u``.
        barriers: the original barriers (``Barrier`` or ``MovingBarrier``) to report.
        steps: number of control steps ``T``.
        dt: the control period (s).
        goal: goal position ``(2,)``, or a flat goal whose first two entries are the position;
            None for no goal.
        goal_radius: distance (m) that counts as reaching the goal, ``>= 0``.
        progress: show a tqdm progress bar on stderr.
        keep_results: keep every step's ``FilterResult`` in ``Rollout.results``.
    """
    if not isinstance(model, FlatSystem):
        raise ArgumentTypeError(f"model must be a FlatSystem, got {type(model).__name__}")
    if not callable(controller):
        raise ArgumentTypeError(
            f"controller must be callable (t, x) -> FilterResult | u, got {controller!r}"
        )
    x0 = finite_array(x0, "x0", shape=(model.state_dim,))
    steps = positive_int(steps, "steps")
    dt = positive_float(dt, "dt")
    goal_radius = nonnegative_float(goal_radius, "goal_radius")
    barriers = barrier_tuple(barriers, allow_moving=True)
    goal_p: Array | None = None
    if goal is not None:
        goal_arr = finite_array(goal, "goal")
        if goal_arr.ndim != 1 or goal_arr.shape[0] < 2:
            raise InvalidArgumentError(
                f"goal must be a position (2,) or a flat goal (n,) with n >= 2, "
                f"got shape {goal_arr.shape}"
            )
        goal_p = goal_arr[:2].copy()

    m = model.input_dim
    t = dt * np.arange(steps + 1)
    x = np.empty((steps + 1, model.state_dim))
    u = np.empty((steps, m))
    xi = np.full(steps, np.nan)
    safe_set_ms = np.zeros(steps)
    qp_ms = np.zeros(steps)
    step_ms = np.zeros(steps)
    status: list[FilterStatus | None] = []
    solver_status: list[str | None] = []
    results: list[FilterResult | None] = []
    x[0] = x0
    for k in tqdm(range(steps), disable=not progress, file=sys.stderr, leave=False):
        start = time.perf_counter()
        out = controller(float(t[k]), x[k].copy())
        step_ms[k] = (time.perf_counter() - start) * 1e3
        if isinstance(out, FilterResult):
            u[k] = finite_array(out.u, f"controller output u at step {k}", shape=(m,))
            xi[k] = out.xi
            safe_set_ms[k] = out.safe_set_ms
            qp_ms[k] = out.qp_ms
            status.append(out.status)
            solver_status.append(out.solver_status)
            results.append(out if keep_results else None)
        else:
            u[k] = finite_array(out, f"controller output u at step {k}", shape=(m,))
            status.append(None)
            solver_status.append(None)
            results.append(None)
        x[k + 1] = model.step(x[k], u[k], dt)
        if not np.all(np.isfinite(x[k + 1])):
            raise InvalidArgumentError(
                f"simulate: the state became non-finite at step {k + 1}: {x[k + 1]}"
            )

    h = barrier_values(model, t, x, barriers)
    excess = np.maximum(u - model.input_upper, model.input_lower - u)
    time_to_goal: float | None = None
    if goal_p is not None:
        inside = np.flatnonzero(np.linalg.norm(x[:, :2] - goal_p, axis=1) <= goal_radius)
        time_to_goal = float(t[inside[0]]) if inside.size else None
    return Rollout(
        t=t,
        x=x,
        u=u,
        status=tuple(status),
        solver_status=tuple(solver_status),
        xi=xi,
        h=h,
        min_barrier=float(h.min(initial=np.inf)),
        input_violation_max=float(max(0.0, excess.max(initial=0.0))),
        reached_goal=time_to_goal is not None,
        time_to_goal_s=time_to_goal,
        infeasible_steps=sum(s is not None and not qp_solved(s) for s in solver_status),
        fallback_steps=sum(s is not None and s.is_backup for s in status),
        safe_set_ms=safe_set_ms,
        qp_ms=qp_ms,
        step_ms=step_ms,
        goal=goal_p,
        goal_radius=goal_radius,
        results=tuple(results) if keep_results else None,
    )
