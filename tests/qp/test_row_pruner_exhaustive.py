"""The row pruner's claim to be exact, against an exhaustive check on the QPs the shields'
filters build: no CBF row is left out of the QP at a step where some admissible plan breaks it,
and the per-step test finds each row's first such step exactly.

A row ``(a, b)`` of the safe set (``h(z) = b - a^T z``) constrains step ``k`` of a plan by
``c_k = h(z_{k+1}) - (1 - alpha) h(z_k) >= xi``, ``xi <= xi_max``. It may be left out at
step ``k`` (dropped by the safe set's reach, or before its start in ``CBFRows``) only if
``min c_k >= xi_max`` over every plan the rest of the QP admits.

Independent truth: the plans written out from the flat dynamics, ``z_j = F^j z_t + S_j v``,
each row's ``c_k`` as a linear function of the whole input sequence ``v``, and

* over the input polytope alone (every step in ``V(z_t)``, nothing else couples the steps):
  the minimum splits into one maximum per step, taken over the vertices of ``V(z_t)`` found
  here by intersecting every ``m`` of its rows (not ``InputSet``'s vertices); exact;
* with the quadrotor's state rows (which couple the steps): one LP per row and step over the
  whole horizon, scipy's HiGHS on the plan's states and inputs as variables, the dynamics as
  equalities and every input and state row of the filter's problem on every step.

The filter's problem is taken from its backend (the problem it is handed), the full safe set
from ``approximate_safe_set`` without a reach, moved inward by the filter's clearance. States:
random ones in random scenes, and for the quadrotor also states at the corner of its speed box
flying at a sphere on the diagonal, where the speed bound the pruner uses for the rows on the
position is nearly tight (a row taken one step late is then a row some plan breaks).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from plants import car_scene, car_states, quad_flat_state, quad_scene
from scipy.optimize import linprog

from fmpc_shield import Ackermann, Quadrotor, Shield
from fmpc_shield.barriers import Sphere
from fmpc_shield.qp.params import MPCParams
from fmpc_shield.safe_set.approximation import approximate_safe_set

DT = 0.05
#: Slack of the exhaustive values (LP tolerances): breakable below ``xi_max - TOL``,
#: unbreakable above ``xi_max + TOL``.
TOL = 1e-6


def filter_problem(shield: Shield, x: np.ndarray, scene, u: np.ndarray):
    """The ``MPCProblem`` the shield's filter hands its backend at ``x`` (None: no QP)."""
    backend, problems = shield.filter.backend, []
    solve = backend.solve_mpc

    def record(problem):
        problems.append(problem)
        return solve(problem)

    backend.solve_mpc = record  # on the instance, removed below
    try:
        shield.filter.filter(x, u, scene)
    finally:
        del backend.solve_mpc
    return problems[0] if problems else None


def full_safe_set(shield: Shield, problem, scene) -> tuple[np.ndarray, np.ndarray]:
    """Every row of the safe set at the problem's state (no reach), with the clearance."""
    params, m = shield.filter.params, shield.model.output_dim
    poly = approximate_safe_set(problem.z0, scene, params.beta, output_dim=m)
    return poly.A, poly.b - params.clearance


def starts_in(problem, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each row's first imposed step in the problem (``N``: left out)."""
    N = problem.structure.horizon
    out = np.full(A.shape[0], N)
    for a, bi, start in zip(problem.rows.A, problem.rows.b, problem.rows.starts, strict=True):
        match = [j for j in range(A.shape[0]) if np.array_equal(A[j], a) and b[j] == bi]
        assert match, "a row of the problem is not a row of the safe set"
        out[match] = start
    return out


def brute_vertices(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Vertices of ``{H v <= g}``: every ``m`` rows' intersection that satisfies the others."""
    m, points = H.shape[1], []
    for rows in itertools.combinations(range(H.shape[0]), m):
        M = H[list(rows)]
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        v = np.linalg.solve(M, g[list(rows)])
        if np.all(H @ v <= g + 1e-9 * (1.0 + np.abs(g))):
            points.append(v)
    return np.array(points)


def plan_maps(problem) -> tuple[np.ndarray, np.ndarray]:
    """``z_j = Z0[j] + S[j] v`` for ``j = 0..N``, ``v`` the stacked inputs ``(N m,)``."""
    s = problem.structure
    N, (n, m) = s.horizon, s.Gd.shape
    Z0, S = [problem.z0], [np.zeros((n, N * m))]
    for j in range(N):
        Z0.append(s.Fd @ Z0[-1])
        S.append(s.Fd @ S[-1])
        S[-1][:, j * m : (j + 1) * m] += s.Gd
    return np.array(Z0), np.array(S)


def least_cbf_over_inputs(problem, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``min c_k`` of each row and step over every input sequence in ``V(z_t)^N``, ``(r, N)``."""
    s = problem.structure
    N, m, alpha = s.horizon, s.input_dim, s.alpha
    Z0, S = plan_maps(problem)
    vertices = brute_vertices(problem.inputs.H, problem.inputs.g)
    # c_k = alpha b - a^T (Z0[k+1] - (1 - alpha) Z0[k]) - a^T (S[k+1] - (1 - alpha) S[k]) v
    gain = np.einsum("rn,knq->rkq", A, S[1:] - (1.0 - alpha) * S[:-1]).reshape(-1, N, N, m)
    worst_inputs = (gain @ vertices.T).max(axis=-1).sum(axis=-1)  # per step, then summed
    return alpha * b[:, None] - A @ (Z0[1:] - (1.0 - alpha) * Z0[:-1]).T - worst_inputs


class StateRowsLP:
    """``min c_k`` over every plan that keeps the problem's input and state rows at every step:
    an LP in ``(z_1..z_N, v_0..v_{N-1})`` with the dynamics as equalities."""

    def __init__(self, problem) -> None:
        s = problem.structure
        N, n = s.horizon, s.flat_dim
        self.n, self.alpha, self.z0 = n, s.alpha, problem.z0
        eye = sp.eye(N)
        shift = sp.eye(N, k=-1)
        self.A_eq = sp.hstack([sp.kron(eye, sp.eye(n)) - sp.kron(shift, s.Fd),
                               -sp.kron(eye, s.Gd)]).tocsc()  # fmt: skip
        self.b_eq = np.concatenate([s.Fd @ problem.z0, np.zeros((N - 1) * n)])
        inputs, state = problem.inputs, problem.state
        self.A_ub = sp.block_diag([sp.kron(eye, state.G), sp.kron(eye, inputs.H)]).tocsc()
        self.b_ub = np.concatenate([np.tile(state.h, N), np.tile(inputs.g, N)])

    def _solve(self, cost: np.ndarray):
        return linprog(cost, A_ub=self.A_ub, b_ub=self.b_ub, A_eq=self.A_eq, b_eq=self.b_eq,
                       bounds=(None, None), method="highs")  # fmt: skip

    def feasible(self) -> bool:
        return self._solve(np.zeros(self.A_eq.shape[1])).status == 0

    def least_cbf(self, a: np.ndarray, b: float, k: int) -> float:
        n, alpha = self.n, self.alpha
        cost = np.zeros(self.A_eq.shape[1])  # minimise -(a^T z_{k+1} - (1 - alpha) a^T z_k)
        cost[k * n : (k + 1) * n] = -a
        constant = alpha * b
        if k:
            cost[(k - 1) * n : k * n] = (1.0 - alpha) * a
        else:
            constant += (1.0 - alpha) * float(a @ self.z0)
        result = self._solve(cost)
        assert result.status == 0, result.message
        return constant + result.fun


def first_below(values: np.ndarray, level: float) -> np.ndarray:
    """Each row's first step with a value below ``level`` (``N``: none)."""
    below = values < level
    return np.where(below.any(axis=1), below.argmax(axis=1), values.shape[1])


def check_first_binding_step(shield: Shield, problem, A, b, least: np.ndarray) -> None:
    """The per-step test (``RowPruner.first_binding_step``) finds the first step at which some
    input sequence breaks each row: exact, up to the LP slack."""
    xi_max = problem.structure.xi_max
    first = shield.filter.pruner.first_binding_step(problem.z0, A, b, problem.inputs.vertices)
    check_starts("first binding step", first, least, xi_max)


def check_starts(what: str, starts: np.ndarray, least: np.ndarray, xi_max: float) -> None:
    """Each row's ``starts`` is the first step at which ``least`` falls below ``xi_max``."""
    lo, hi = first_below(least, xi_max + TOL), first_below(least, xi_max - TOL)
    wrong = np.flatnonzero((starts < lo) | (starts > hi))
    assert not wrong.size, (
        f"{what} of rows {wrong.tolist()}: {starts[wrong].tolist()}; the first step at which "
        f"an input sequence breaks them: {hi[wrong].tolist()}"
    )


# ------------------------------------------------------------------------------ the car
def car_problems(seed: int, count: int):
    rng = np.random.default_rng(seed)
    shield = Shield(Ackermann(), DT)
    found = []
    while len(found) < count:
        scene = car_scene(rng)
        for x in car_states(rng, scene, 4):
            u = rng.uniform(shield.model.input_lower, shield.model.input_upper)
            problem = filter_problem(shield, x, scene, u)
            if problem is not None and len(found) < count:
                found.append((shield, problem, scene))
    return found


@pytest.mark.parametrize("seed", range(3))
def test_the_car_s_rows_start_exactly_where_a_plan_can_break_them(seed):
    """The car (no state rows): each row of the safe set is in the QP from exactly the first
    step at which some admissible input sequence breaks it, and left out if none does (the
    safe set's reach and the per-step test together)."""
    binding = 0
    for shield, problem, scene in car_problems(seed, 4):
        A, b = full_safe_set(shield, problem, scene)
        least = least_cbf_over_inputs(problem, A, b)
        xi_max, starts = problem.structure.xi_max, starts_in(problem, A, b)
        check_starts("the QP's start", starts, least, xi_max)  # N: left out of the QP
        check_first_binding_step(shield, problem, A, b, least)
        binding += int(np.sum((starts > 0) & (starts < problem.structure.horizon)))
    assert binding >= 2  # rows whose first binding step lies inside the horizon were checked


# ------------------------------------------------------------------------------ the quadrotor
def racing_state(rng: np.random.Generator, model: Quadrotor, clearance: float, late_row: str):
    """At a corner of the speed box, unaccelerated (so holding still is admissible and moves
    the position by ``dt s`` a step along the diagonal, ``s = sqrt(3) v_max``), flying at two
    spheres on its diagonal: one at a random distance, one near the end of the horizon whose
    distance ``D`` (``late_row``: the row's distance ``"before"`` or ``"after"`` the clearance)
    is where that plan breaks it first at the last step (``alpha (D - k dt s) - dt s <
    xi_max`` from ``k = N - 1``)."""
    d = rng.choice([-1.0, 1.0], 3)
    direction, s = d / np.sqrt(3.0), np.sqrt(3.0) * model.speed_max
    params = MPCParams()  # the shield's filter's dt, horizon, alpha and xi_max
    ds, N = params.dt * s, params.horizon
    late = (N - 2 + rng.uniform(0.2, 0.8)) * ds + (ds + params.xi_max) / params.alpha
    scene = []
    for D in (rng.uniform(2.0, 20.0), late - clearance * (late_row == "before")):
        r = rng.uniform(0.3, 1.5)  # D: the row's distance, clearance included
        scene.append(Sphere((D + r + clearance) * direction, r))
    return tuple(scene), np.concatenate([np.zeros(3), d * model.speed_max, np.zeros(3)])


def quad_problems(seed: int, states: str, count: int):
    """``count`` filter problems with a feasible QP: ``states`` ``"random"`` (random scenes),
    ``"racing"`` or ``"racing-late"`` (``racing_state``, the late row placed by its distance
    before or after the clearance)."""
    rng = np.random.default_rng(seed)
    model = Quadrotor()
    shield = Shield(model, DT)
    clearance, found = shield.filter.params.clearance, []
    for _ in range(100):
        if states == "random":
            scene = quad_scene(rng)
            z = quad_flat_state(rng, scene)
        else:
            late_row = "after" if states == "racing-late" else "before"
            scene, z = racing_state(rng, model, clearance, late_row)
        u = rng.uniform(model.input_lower, model.input_upper)
        problem = filter_problem(shield, model.from_flat(z), scene, u)
        if problem is not None and (lp := StateRowsLP(problem)).feasible():
            found.append((shield, problem, scene, lp))  # (infeasible: every row is implied)
            if len(found) == count:
                return found
    raise AssertionError("too few states with a feasible QP")


def check_quad_problem(shield: Shield, problem, scene, lp: StateRowsLP) -> int:
    """No row left out at a step where a plan keeping the input and state rows breaks it;
    returns how many rows start exactly at such a step (the pruner is tight there)."""
    A, b = full_safe_set(shield, problem, scene)
    least = least_cbf_over_inputs(problem, A, b)  # a lower bound of the LP's values
    check_first_binding_step(shield, problem, A, b, least)
    xi_max, N, tight = problem.structure.xi_max, problem.structure.horizon, 0
    for i, start in enumerate(starts_in(problem, A, b)):
        for k in range(min(start + 1, N)):  # the steps left out, and the first one imposed
            if least[i, k] >= xi_max + TOL:
                continue  # no input sequence breaks it, so no plan does
            value = lp.least_cbf(A[i], b[i], k)
            left_out = "left out of the QP" if start == N else f"imposed from step {start}"
            assert k == start or value >= xi_max - TOL, (
                f"row {i} (distance {b[i] - A[i] @ problem.z0:.4f}) is {left_out}, but a plan "
                f"gives c_{k} = {value:.6f} < xi_max = {xi_max}"
            )
            tight += int(k == start and start > 0 and value < xi_max - TOL)
    return tight


@pytest.mark.parametrize(("seed", "states"), [(0, "random"), (1, "racing"), (2, "racing")])
def test_the_quadrotor_s_rows_are_never_left_out_where_a_plan_can_break_them(seed, states):
    """The quadrotor: a row is left out at a step (the safe set's reach, the per-step test, the
    speed bound for the rows on the position) only where no plan keeping the input and state
    rows breaks it; the per-step test is exact over the input polytope alone. In the racing
    states the speed bound is nearly tight: rows start at the first step a plan breaks them."""
    tight = sum(check_quad_problem(*case) for case in quad_problems(seed, states, 3))
    assert states == "random" or tight >= 3


def test_a_row_within_the_reach_only_after_the_clearance_is_kept():
    # the filter once dropped the rows beyond the reach by their distance before the clearance
    # moved them inward: a row within the reach after the clearance was left out
    for case in quad_problems(3, "racing-late", 3):
        check_quad_problem(*case)
