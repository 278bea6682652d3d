"""The guarantee between samples: the bounds of safety.md and braking.md, and their rule.

Truth: the tangent-circle inequality against the closed-form circles; each model's path
within a step sampled densely (the exact step at fractions of ``dt``, itself checked against
RK4 in ``test_flat.py``) against the maneuvers certified at the step's ends; closed loops
whose paths between samples, sampled densely, never enter a barrier.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plants import CAR, CASES, POINT, Case

from fmpc_shield import Shield
from fmpc_shield.barriers import Circle
from fmpc_shield.certificates.backup import default_backup
from fmpc_shield.certificates.braking import BrakingBackup
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.gatekeeper import Gatekeeper
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.double_integrator import DoubleIntegrator

cases = pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
CARS = [
    Ackermann(),
    Ackermann(curvature_range=(-0.05, 0.2)),
    Ackermann(a_s=-0.5, b_s=2.0),
    Ackermann(a_s=-3.0, b_s=1.0, speed_range=(1.0, 20.0)),
]


def circle_point(k: float, sigma: float) -> complex:
    """The point at arc length ``sigma`` on the circle (line, ``k = 0``) of curvature ``k``
    through 0, tangent to the real axis there: ``(e^{ik sigma} - 1) / (ik)``."""
    if k == 0.0:
        return complex(sigma)
    return 2.0 * np.sin(k * sigma / 2.0) / k * np.exp(0.5j * k * sigma)


def distance_to_circle(p: complex, k: float) -> float:
    """Distance from ``p`` to the circle (line, ``k = 0``) of curvature ``k`` through 0 tangent
    to the real axis: ``| |p - i/k| - 1/|k| |`` written without cancellation for small ``k``."""
    return abs(k * abs(p) ** 2 - 2.0 * p.imag) / (abs(k * p - 1j) + 1.0)


@settings(max_examples=200, deadline=None)
@given(
    st.one_of(st.floats(-0.5, 0.5), st.just(0.0)),
    st.one_of(st.floats(-0.5, 0.5), st.just(0.0)),
    st.floats(0.0, 40.0),
)
def test_tangent_circle_inequality(k1, k2, sigma):
    """The point at arc length ``sigma`` on one circle is within ``|k1 - k2| sigma^2 / 2`` of
    the other circle tangent to it at the start (safety.md), tightly for small ``sigma``."""
    d = distance_to_circle(circle_point(k1, sigma), k2)
    bound = abs(k1 - k2) * sigma**2 / 2.0
    assert d <= bound + 1e-12 * (1.0 + sigma)
    # tight to second order: the next term is of relative order |k| sigma (the turn), so both
    # the curvature gap's and the turn's products with sigma must be small
    small = abs(k1 - k2) * sigma < 1e-2 and max(abs(k1), abs(k2)) * sigma < 1e-2
    if small and bound > 1e-9:
        assert d >= 0.99 * bound


def car_path(model: Ackermann, x: np.ndarray, u: np.ndarray, dt: float, n: int = 2001):
    """The states at ``n`` times of one step (the exact step at fractions of ``dt``)."""
    t = np.linspace(0.0, dt, n)
    return np.stack([model.step(x, u, ti) for ti in t])


def worst_ring_distance(model: Ackermann, x: np.ndarray, u: np.ndarray, dt: float) -> float:
    """Largest distance over the step's samples to the nearer of the rings at its two ends,
    over every pair of options (any of them may be the certified one)."""
    backup = BackupCircles(model)
    path = car_path(model, x, u, dt)
    p = path[:, 0] + 1j * path[:, 1]
    centres = [c @ [1, 1j] for c in (backup.circles(path[0])[0], backup.circles(path[-1])[0])]
    worst = 0.0
    for k0 in range(2):
        for k1 in range(2):
            d0 = np.abs(np.abs(p - centres[0][k0]) - backup.radii[k0])
            d1 = np.abs(np.abs(p - centres[1][k1]) - backup.radii[k1])
            worst = max(worst, float(np.minimum(d0, d1).max()))
    return worst


@pytest.mark.parametrize("model", CARS, ids=range(len(CARS)))
@pytest.mark.parametrize("dt", [0.05, 0.2357, 0.5, 3.0])
def test_car_bound_against_the_dense_worst_case(model, dt):
    """Fastest start and command, the hardest turns and straight: the path stays within
    ``step_deviation(dt)`` of a ring certified at an end, and the hardest turn against the
    other ring comes close to the bound (it is attained as ``dt -> 0``)."""
    bound = BackupCircles(model).step_deviation(dt)
    s0 = model.state_speed_range[1]
    k_lo, k_hi = model.curvature_range
    x = np.array([1.0, -2.0, 0.4, s0])
    inputs = [np.array([model.speed_range[1], k]) for k in (k_lo, 0.0, k_hi)]
    worst = max(worst_ring_distance(model, x, u, dt) for u in inputs)
    assert worst <= bound
    if dt <= 0.05:
        assert worst >= 0.99 * bound


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(range(len(CARS))),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(-np.pi, np.pi),
    st.floats(0.01, 1.5),
)
def test_car_bound_holds_for_any_state_and_input(car, f_speed, f_cmd, f_kappa, theta, dt):
    model = CARS[car]
    lo, hi = model.state_speed_range
    x = np.array([3.0, 4.0, theta, lo + f_speed * (hi - lo)])
    u = model.input_lower + np.array([f_cmd, f_kappa]) * (model.input_upper - model.input_lower)
    assert worst_ring_distance(model, x, u, dt) <= BackupCircles(model).step_deviation(dt)


def box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p - np.clip(p, lo, hi), axis=-1)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(0.3, 4.0),
    st.floats(0.01, 0.5),
    st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
)
def test_braking_bound_against_dense_sampling(accel, dt, v, f_u):
    """A held input's path stays within ``step_deviation(dt)`` of the braking path from the
    same state at the same time, hence of the braking box ``B(x)`` (braking.md)."""
    model = DoubleIntegrator(accel)
    backup = BrakingBackup(model, dt=dt)
    x = np.array([0.5, -1.0, *v])
    u = accel * np.array(f_u)
    u_b = backup.command(x, 0)
    t = np.linspace(0.0, dt, 401)[:, None]
    path = x[:2] + x[2:] * t + 0.5 * u * t * t
    braking = x[:2] + x[2:] * t + 0.5 * u_b * t * t
    bound = backup.step_deviation(dt)
    assert np.linalg.norm(path - braking, axis=1).max() <= bound * (1 + 1e-12)
    assert box_distance(path, *backup.box(x)).max() <= bound * (1 + 1e-12)


def test_braking_bound_is_attained_at_the_same_time():
    """Braking at ``-a`` on both axes while the input held is ``+a``: at ``t = dt`` the two
    paths are exactly ``|u_max - u_min| dt^2 / 2`` apart."""
    model, dt = DoubleIntegrator(2.0), 0.1
    backup = BrakingBackup(model, dt=dt)
    x = np.array([0.0, 0.0, 3.0, 3.0])
    np.testing.assert_array_equal(backup.command(x, 0), [-2.0, -2.0])
    gap = model.step(x, np.array([2.0, 2.0]), dt) - model.step(x, backup.command(x, 0), dt)
    assert np.linalg.norm(gap[:2]) == pytest.approx(backup.step_deviation(dt), rel=1e-12)


# ----------------------------------------------------------------------------- the rule


@cases
def test_a_margin_below_the_bound_is_refused(case):
    """``Shield(certify=True)`` and ``Gatekeeper`` refuse ``margin < step_deviation(dt)``,
    stating the bound, the dt, the rule and the largest dt the margin allows; that dt is
    accepted, and so is a margin equal to the bound."""
    backup = case.one_step_backup(0.2)
    one = {"backup": "circles"} if case.name == "car" else {}  # the car's default needs none
    dt_max = {"car": 0.235702, "point": 0.265914}[case.name]
    bound = backup.step_deviation(0.5)
    with pytest.raises(ValueError, match="step_deviation") as info:
        Shield(case.model, 0.5, **one)
    message = str(info.value)
    assert f"{bound:g} m" in message and "dt=0.5 s" in message
    assert "margin >= step_deviation(dt)" in message and f"dt <= {dt_max} s" in message
    with pytest.raises(ValueError, match="step_deviation"):
        Gatekeeper(case.model, case.one_step_backup(0.2), 0.5) if one else Gatekeeper(
            case.model, default_backup(case.model, dt=0.5, margin=0.2), 0.5
        )
    with pytest.raises(ValueError, match="allows no dt > 0"):
        Shield(case.model, case.dt, margin=0.0, **one)
    Shield(case.model, dt_max, **one)
    assert backup.step_deviation(dt_max) <= 0.2 < backup.step_deviation(dt_max * 1.00001)
    bound_05 = case.one_step_backup(0.2) if one else default_backup(case.model, dt=0.5)
    Shield(case.model, 0.5, margin=bound_05.step_deviation(0.5), **one)
    Shield(case.model, 0.5, certify=False)  # the bare filter certifies nothing
    if one:  # committed trajectories: any dt and any margin >= 0
        Shield(case.model, 0.5)
        Shield(case.model, case.dt, margin=0.0)


def test_a_braking_backup_for_another_dt_is_refused():
    backup = BrakingBackup(POINT.model, dt=0.05)
    with pytest.raises(ValueError, match=r"built for inputs held dt=0\.05 s"):
        Shield(POINT.model, 0.1, backup=backup)
    with pytest.raises(ValueError, match=r"built for inputs held dt=0\.05 s"):
        Gatekeeper(POINT.model, backup, 0.04)


def test_step_deviation_is_nondecreasing_and_validates_dt():
    dts = np.linspace(0.001, 5.0, 200)
    for backup in (BackupCircles(CAR.model), BrakingBackup(POINT.model, dt=0.05)):
        values = [backup.step_deviation(dt) for dt in dts]
        assert np.all(np.diff(values) >= 0.0)
        with pytest.raises(ValueError, match="dt must be > 0"):
            backup.step_deviation(0.0)


# ----------------------------------------------------------------------------- closed loops


def dense_path(case: Case, x: np.ndarray, u: np.ndarray, dt: float, n: int = 40):
    return np.stack([case.model.step(x, u, t) for t in np.linspace(0.0, dt, n)[1:]])


def lowest_between(case: Case, dt: float, backup, seed: int, steps: int = 150):
    """Closed loop under the gatekeeper with random (also out-of-box) candidates: the least
    ``h`` over every barrier at the samples, and along the densely sampled path."""
    rng = np.random.default_rng(seed)
    scene = case.random_scene(rng)
    x = case.certified_start(rng, scene, backup)
    if x is None:
        return np.inf, np.inf
    gate = Gatekeeper(case.model, backup, dt)
    lo, hi = case.model.input_lower, case.model.input_upper
    at_samples = along = np.inf
    for _ in range(steps):
        u = gate.step(x, rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo)), scene).u
        z = case.model.to_flat(dense_path(case, x, u, dt))
        along = min(along, min(float(b.h(z).min()) for b in scene))
        x = case.model.step(x, u, dt)
        at_samples = min(at_samples, min(float(b.h(case.model.to_flat(x))) for b in scene))
    return at_samples, along


@cases
@pytest.mark.parametrize("seed", range(4))
def test_with_the_bound_as_margin_the_whole_path_is_clear(case, seed):
    dt = 0.2
    bound = default_backup(case.model, dt=dt).step_deviation(dt)
    backup = default_backup(case.model, dt=dt, margin=bound)
    at_samples, along = lowest_between(case, dt, backup, seed)
    assert at_samples >= 0.0 and along >= 0.0


class Unbounded(BackupCircles):
    """Backup circles that claim the path never strays between samples (so a gatekeeper
    accepts a margin of zero), to show what the rule prevents."""

    def step_deviation(self, dt: float) -> float:
        return 0.0


class UnboundedBraking(BrakingBackup):
    def step_deviation(self, dt: float) -> float:
        return 0.0


def grazing_disc(dt: float, gap: float, radius: float = 0.5):
    """The car at full speed turning hard right from rest heading, and a disc beyond the
    path's middle, ``gap`` clear of both left rings (those of the step's ends). Returns
    ``(x0, u, disc, depth)`` with ``depth`` how far the middle of the path is inside the disc
    (negative: outside)."""
    model = CAR.model
    x0, u = np.array([0.0, 0.0, 0.0, 12.0]), np.array([12.0, -0.1])
    backup = BackupCircles(model, margin=0.0)
    mid = model.step(x0, u, dt / 2)[:2]
    centres = [backup.circles(x)[0][0] for x in (x0, model.step(x0, u, dt))]
    out = sum((mid - c) / np.linalg.norm(mid - c) for c in centres)
    out /= np.linalg.norm(out)

    def clear(t: float) -> float:  # the disc's clearance from the rings, centred at mid + t out
        return min(np.linalg.norm(mid + t * out - c) for c in centres) - 10.0 - radius

    lo, hi = -1.0, 2.0
    for _ in range(200):  # clear() grows with t: bisect for clear(t) = gap
        t = 0.5 * (lo + hi)
        lo, hi = (t, hi) if clear(t) < gap else (lo, t)
    return x0, u, Circle(mid + hi * out, radius), radius - hi


def test_a_grazing_disc_is_entered_between_samples_without_the_rule():
    """Margin 0 (what the rule now refuses): a disc 1 mm clear of the rings at both ends is
    entered by the path in between, by about the bound, while the samples stay clear."""
    dt = 0.2
    x0, u, disc, _ = grazing_disc(dt, gap=0.001)
    gate = Gatekeeper(CAR.model, Unbounded(CAR.model, margin=0.0), dt)
    res = gate.step(x0, u, [disc])
    assert res.certified and not res.backup_used  # both ends certified at margin 0
    path = dense_path(CAR, x0, u, dt, 400)[:, :2]
    entered = disc.radius - np.linalg.norm(path - disc.center, axis=1).min()
    assert entered > 0.9 * BackupCircles(CAR.model).step_deviation(dt) - 0.001
    assert disc.h(CAR.model.to_flat(res.next_state)) > 0.0


def test_at_the_margin_the_grazing_candidate_passes_and_keeps_clear():
    """Margin = bound and the disc exactly that far from the rings at both ends: the candidate
    is certified, and the path between the samples keeps outside the disc."""
    dt = 0.2
    bound = BackupCircles(CAR.model).step_deviation(dt)
    x0, u, disc, depth = grazing_disc(dt, gap=bound * (1 + 1e-9))
    gate = Gatekeeper(CAR.model, BackupCircles(CAR.model, margin=bound), dt)
    res = gate.step(x0, u, [disc])
    assert res.certified and not res.backup_used
    path = dense_path(CAR, x0, u, dt, 400)[:, :2]
    assert np.linalg.norm(path - disc.center, axis=1).min() >= disc.radius
    assert -0.15 * bound < depth < 0.0  # a tight placement: within 15% of the bound


def test_a_disc_between_two_braking_boxes_is_entered_without_the_rule():
    """The point mass at rest accelerating along x: a small disc beside the path between its
    start and end boxes, clear of both at margin 0, is entered between the samples."""
    model, dt = POINT.model, 0.2
    x0, u = np.zeros(4), np.array([model.accel_max, 0.0])
    end = model.step(x0, u, dt)
    disc = Circle((end[0] / 2, 0.005), 0.01)
    gate = Gatekeeper(model, UnboundedBraking(model, dt=dt, margin=0.0), dt)
    res = gate.step(x0, u, [disc])
    assert res.certified and not res.backup_used
    path = dense_path(POINT, x0, u, dt, 400)
    assert disc.h(path).min() < 0.0 and disc.h(res.next_state) > 0.0
