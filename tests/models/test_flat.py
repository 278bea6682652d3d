"""Flat Ackermann model: maps, exact discretisation, the input polytope (eq. 13-16) and the
exact step (math.md section 1), against RK4 at a thousandth of the step."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.flat import discretize_chain, integrator_chain, rk4_step

MODEL = Ackermann()
finite = st.floats(-100, 100, allow_nan=False)
heading = st.floats(-np.pi + 1e-6, np.pi - 1e-6)
speed = st.floats(0.5, 20.0)
s_cmd = st.floats(3.0, 12.0)
kappa = st.floats(-0.1, 0.1)


@settings(max_examples=50, deadline=None)
@given(finite, finite, heading, speed)
def test_flat_state_round_trip(px, py, theta, s):
    x = np.array([px, py, theta, s])
    np.testing.assert_allclose(MODEL.from_flat(MODEL.to_flat(x)), x, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(finite, finite, heading, speed, s_cmd, kappa)
def test_flat_input_inverse(px, py, theta, s, sc, k):
    x = np.array([px, py, theta, s])
    u = np.array([sc, k])
    z = MODEL.to_flat(x)
    np.testing.assert_allclose(MODEL.physical_input(z, MODEL.flat_input(x, u)), u, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(heading, speed, s_cmd, kappa)
def test_flat_input_is_the_second_derivative_of_position(theta, s, sc, k):
    """psi(x, u) must equal d^2/dt^2 of the position under eq. 13 (central differences)."""
    x = np.array([1.0, -2.0, theta, s])
    u = np.array([sc, k])
    h = 1e-4
    xp = MODEL.step(x, u, h)
    xm = MODEL.step(x, u, -h)
    accel = (xp[:2] - 2 * x[:2] + xm[:2]) / h**2
    np.testing.assert_allclose(MODEL.flat_input(x, u), accel, rtol=1e-4, atol=1e-4)


def test_maps_are_vectorised():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(size=(7, 2)), rng.uniform(-3, 3, 7), rng.uniform(3, 12, 7)])
    u = np.column_stack([rng.uniform(3, 12, 7), rng.uniform(-0.1, 0.1, 7)])
    z = MODEL.to_flat(x)
    assert z.shape == (7, 4)
    np.testing.assert_allclose(MODEL.physical_input(z, MODEL.flat_input(x, u)), u, atol=1e-10)
    np.testing.assert_allclose(z[3], MODEL.to_flat(x[3]))


def _bits(a: np.ndarray) -> bytes:
    return np.asarray(a).tobytes()


@pytest.mark.parametrize("car", [Ackermann(), Ackermann(a_s=-0.5, b_s=2.0)])
def test_single_state_fast_paths_keep_the_bits_of_the_general_path(car):
    """A single float64 vector takes the maps' float fast path; the same vector as a list takes
    the general path: the same bits for every map and ``step`` at several ``dt`` (curvatures of
    zero and signed zero, inputs on and beyond the bounds). Against a batch: the same bits,
    except ``physical_input``'s powers of the speed (numpy's square and SIMD power there, C's
    ``pow`` on one vector), equal up to rounding."""
    rng = np.random.default_rng(7)
    n = 400
    x = np.column_stack([rng.uniform(-1e3, 1e3, (n, 2)), rng.uniform(-50.0, 50.0, n),
                         rng.uniform(0.5, 30.0, n)])  # fmt: skip
    u = np.column_stack([rng.uniform(0.0, 15.0, n), rng.uniform(-0.2, 0.2, n)])
    u[:20, 1] = 0.0
    u[20:40, 1] = -0.0
    u[40:50] = car.input_lower  # on the bounds
    u[50:60] = car.input_upper
    z = np.column_stack([rng.uniform(-1e3, 1e3, (n, 2)), rng.uniform(-15.0, 15.0, (n, 2))])
    v = rng.uniform(-10.0, 10.0, (n, 2))
    dts = (0.05, 0.3, 2.0)

    def maps(x, u, z, v):
        out = {
            "to_flat": car.to_flat(x),
            "flat_input": car.flat_input(x, u),
            "physical_input": car.physical_input(z, v),
            "clip_input": car.clip_input(u),
            **{f"step {dt}": car.step(x, u, dt) for dt in dts},
        }
        if np.ndim(z) == 1:
            out["input_polytope"] = np.concatenate([a.ravel() for a in car.input_polytope(z)])
        return out

    batch = maps(x, u, z, v)
    for i in range(n):
        fast = maps(x[i], u[i], z[i], v[i])
        general = maps(list(x[i]), list(u[i]), list(z[i]), list(v[i]))
        for name, out in fast.items():
            assert out.dtype == np.float64 and _bits(out) == _bits(general[name]), (name, i)
            if name == "physical_input":
                np.testing.assert_allclose(out, batch[name][i], rtol=1e-12, atol=1e-12)
            elif name != "input_polytope":
                assert _bits(out) == _bits(batch[name][i]), (name, i)
    # what is not a finite float64 vector takes the general path, with its checks
    assert _bits(car.to_flat(x[0].astype(np.float32))) == _bits(
        car.to_flat(x[0].astype(np.float32).astype(float))
    )
    with pytest.raises(ValueError, match="x must be finite"):
        car.flat_input(np.array([0.0, 0.0, np.inf, 5.0]), u[0])
    with pytest.raises(ValueError, match="zero speed"):
        car.physical_input(np.array([1.0, 2.0, 0.0, 0.0]), v[0])
    with pytest.raises(ValueError, match="z must be finite"):
        car.input_polytope(np.array([1.0, 2.0, np.nan, 3.0]))
    assert np.isnan(car.clip_input(np.array([np.nan, 0.0]))[0])


@pytest.mark.parametrize("car", [Ackermann(), Ackermann(a_s=-0.5, b_s=2.0)])
def test_plan_inputs_kernel_keeps_the_bits_of_numpys_psi_inv_and_clip(car):
    """``plan_inputs`` of ``(k, 4)`` and ``(k, 2)`` rows (a compiled loop, numpy's ``hypot``
    and power) against ``np.clip(psi^-1)`` in numpy: the same bits, over five orders of
    magnitude, on and beyond the bounds, with infinities and NaNs; None at zero speed."""
    rng = np.random.default_rng(11)
    for scale in (1e-2, 1.0, 1e1, 1e3, 1e200):
        z = rng.normal(size=(300, 4)) * scale
        v = rng.normal(size=(300, 2)) * rng.choice([1e-3, 1.0, 1e3, 1e300], size=(300, 1))
        v[:5] = [[np.inf, 1.0], [-np.inf, 0.0], [1.0, np.nan], [0.0, -0.0], [-0.0, 0.0]]
        with np.errstate(all="ignore"):  # overflows to infinity, inf - inf: both sides
            expect = np.clip(car._psi_inv(z, v), car.input_lower, car.input_upper)
            assert _bits(car.plan_inputs(z, v)) == _bits(expect)
    z[7, 2:] = 0.0
    assert car.plan_inputs(z, v) is None


@pytest.mark.parametrize("m,q", [(1, 1), (2, 2), (3, 2), (2, 3), (1, 4)])
def test_zoh_matches_matrix_exponential(m, q):
    dt = 0.05
    F, G = integrator_chain(m, q)
    n = m * q
    block = np.zeros((n + m, n + m))
    block[:n, :n] = F
    block[:n, n:] = G
    expm = scipy.linalg.expm(block * dt)
    Fd, Gd = discretize_chain(m, q, dt)
    np.testing.assert_allclose(Fd, expm[:n, :n], atol=1e-14)
    np.testing.assert_allclose(Gd, expm[:n, n:], atol=1e-14)


@settings(max_examples=30, deadline=None)
@given(heading, st.floats(1.0, 15.0))
def test_input_polytope_is_the_image_of_the_box(theta, s):
    """Sampled flat inputs lie in V(z) exactly when their physical input lies in the box."""
    x = np.array([0.0, 0.0, theta, s])
    z = MODEL.to_flat(x)
    H, g = MODEL.input_polytope(z)
    rng = np.random.default_rng(1)
    u = np.column_stack([rng.uniform(0.0, 15.0, 400), rng.uniform(-0.2, 0.2, 400)])
    v = MODEL.flat_input(np.broadcast_to(x, (400, 4)), u)
    in_box = np.all((u >= MODEL.input_lower) & (u <= MODEL.input_upper), axis=1)
    in_poly = np.all(v @ H.T <= g + 1e-9, axis=1)
    slack = np.min(np.abs(v @ H.T - g), axis=1)
    decided = slack > 1e-7  # points on a face are decided by rounding; skip them
    np.testing.assert_array_equal(in_box[decided], in_poly[decided])
    corners = np.array([[3.0, -0.1], [3.0, 0.1], [12.0, -0.1], [12.0, 0.1]])
    vc = MODEL.flat_input(np.broadcast_to(x, (4, 4)), corners)
    assert np.all(vc @ H.T <= g + 1e-8 * max(1.0, s**3))


def test_input_helpers():
    assert MODEL.min_turn_radius == pytest.approx(10.0)
    np.testing.assert_allclose(MODEL.clip_input([20.0, -1.0]), [12.0, -0.1])
    assert MODEL.input_violation([12.5, 0.0]) == pytest.approx(0.5)
    assert MODEL.input_violation([5.0, 0.05]) == 0.0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"b_s": 0.0}, "b_s must be > 0"),
        ({"b_s": -1.0}, "b_s must be > 0"),
        ({"a_s": float("nan")}, "a_s must be finite"),
        ({"a_s": 0.0}, "a_s must be < 0"),
        ({"a_s": 0.3}, "a_s must be < 0"),
        ({"speed_range": (0.0, 12.0)}, "speed_range"),
        ({"speed_range": (5.0, 4.0)}, "speed_range"),
        ({"curvature_range": (0.1, -0.1)}, "curvature_range"),
    ],
)
def test_model_parameters_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Ackermann(**kwargs)


def test_map_inputs_are_validated():
    with pytest.raises(ValueError, match="x must be finite"):
        MODEL.to_flat([0.0, np.nan, 0.0, 5.0])
    with pytest.raises(ValueError, match="last dimension 4"):
        MODEL.to_flat([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="u must be finite"):
        MODEL.flat_input([0, 0, 0, 5.0], [np.inf, 0.0])
    with pytest.raises(ValueError, match="zero speed"):
        MODEL.physical_input([0, 0, 0, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="dt must be > 0"):
        discretize_chain(2, 2, -0.1)
    with pytest.raises(TypeError, match="x must be an array of real numbers"):
        MODEL.to_flat(["a", "b", "c", "d"])


# ----------------------------------------------------------------------------- the exact step


def fine_rk4(model: Ackermann, x: np.ndarray, u: np.ndarray, dt: float, n: int = 1000):
    """RK4 at ``dt / n`` of the ODE (eq. 13), the truth for the closed-form step."""
    h = dt / n
    for _ in range(n):
        x = rk4_step(model.dynamics, x, u, h)
    return x


CARS = [Ackermann(), Ackermann(a_s=-0.5, b_s=2.0), Ackermann(a_s=-3.0, b_s=1.0)]


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(range(len(CARS))),
    finite,
    finite,
    heading,
    st.floats(0.5, 30.0),
    s_cmd,
    st.one_of(kappa, st.just(0.0), st.floats(-1e-9, 1e-9)),
    st.floats(0.01, 5.0),
)
def test_step_is_the_exact_solution(car, px, py, theta, s, sc, k, dt):
    """The closed form meets RK4 at ``dt / 1000`` (global error ~1e-13 here) for any dt, also
    for other speed loops and for a curvature of zero or nearly zero."""
    model = CARS[car]
    x, u = np.array([px, py, theta, s]), np.array([sc, k])
    truth = fine_rk4(model, x, u, dt)
    np.testing.assert_allclose(model.step(x, u, dt), truth, rtol=1e-10, atol=1e-9)


def test_step_is_continuous_through_zero_curvature():
    """No branch at kappa = 0: tiny curvatures give the straight line up to their own effect."""
    x = np.array([3.0, -1.0, 0.7, 5.0])
    straight = MODEL.step(x, [8.0, 0.0], 0.4)
    L = MODEL.arc_length(5.0, 8.0, 0.4)
    np.testing.assert_allclose(straight[:2], x[:2] + L * np.array([np.cos(0.7), np.sin(0.7)]))
    for k in (1e-300, -1e-300, 1e-15, 1e-12):
        bent = MODEL.step(x, [8.0, k], 0.4)
        lateral = k * L * L / 2.0  # the first-order offset of an arc from its tangent
        assert np.all(np.isfinite(bent))
        np.testing.assert_allclose(bent[:2], straight[:2], atol=abs(lateral) + 1e-14)
        assert bent[2] - straight[2] == pytest.approx(k * L, abs=1e-15)


def test_step_is_vectorised_over_leading_axes():
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.normal(size=(3, 5, 2)).reshape(15, 2), rng.uniform(-3, 3, 15),
                         rng.uniform(3, 12, 15)]).reshape(3, 5, 4)  # fmt: skip
    u = np.stack([rng.uniform(3, 12, (3, 5)), rng.uniform(-0.1, 0.1, (3, 5))], axis=-1)
    batch = MODEL.step(x, u, 0.3)
    assert batch.shape == (3, 5, 4)
    for i in range(3):
        for j in range(5):
            assert batch[i, j].tobytes() == MODEL.step(x[i, j], u[i, j], 0.3).tobytes()
    shared = MODEL.step(x, u[0, 0], 0.3)  # one input for every state
    np.testing.assert_array_equal(shared[1, 2], MODEL.step(x[1, 2], u[0, 0], 0.3))


@pytest.mark.parametrize(
    "a_s,b_s,expected",
    [(-1.2, 1.2, (3.0, 12.0)), (-1.0, 2.0, (3.0, 24.0)), (-2.0, 1.0, (1.5, 12.0))],
)
def test_state_speed_range_is_the_invariant_hull(a_s, b_s, expected):
    """The hull of the commanded box and the steady states; the speed, integrated by RK4 from
    anywhere in it under random held inputs and periods, never leaves it."""
    model = Ackermann(a_s=a_s, b_s=b_s)
    assert model.state_speed_range == pytest.approx(expected)
    lo, hi = model.state_speed_range
    rng = np.random.default_rng(3)
    s = rng.uniform(lo, hi, 64)
    for _ in range(20):
        x = np.column_stack([np.zeros((64, 3)), s])
        u = np.column_stack([rng.choice([3.0, 12.0], 64), np.zeros(64)])
        s = fine_rk4(model, x, u, float(rng.uniform(0.01, 3.0)), n=200)[:, 3]
        assert np.all(s >= lo - 1e-9) and np.all(s <= hi + 1e-9)


@pytest.mark.parametrize("model", CARS)
def test_max_step_arc_is_the_longest_step(model):
    """The largest distance of one step, from a grid of start speeds over the state range and
    commands over the box, integrated by RK4 (``L' = s``): ``max_step_arc`` attains it."""
    lo, hi = model.state_speed_range
    for dt in (0.05, 0.7, 4.0):
        longest = 0.0
        for s0 in np.linspace(lo, hi, 5):
            for sc in np.linspace(*model.speed_range, 5):
                # The position along a straight line is the arc length.
                x = fine_rk4(model, np.array([0.0, 0.0, 0.0, s0]), np.array([sc, 0.0]), dt, 400)
                longest = max(longest, x[0])
        assert model.max_step_arc(dt) == pytest.approx(longest, rel=1e-9)
