"""Convex safe-set approximation (paper Section III, eq. 9, 10; math.md section 5).

Truth used here is independent of the code under test: analytic eigen-structure, Monte Carlo
sampling of the polytope against the original barriers, and the extent along the motion.
The contact points and keep-in facets are tested against their own truth in
``test_contacts.py`` and ``test_keep_in.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from oracles import random_obstacle

from fmpc_shield.barriers import (
    Barrier,
    Capsule,
    Circle,
    Ellipse,
    KeepInEllipse,
    KeepInEllipsoid,
    MovingBarrier,
    rotation,
)
from fmpc_shield.errors import NoSafeSetError, UnsupportedBarrierError
from fmpc_shield.safe_set.approximation import (
    DEFAULT_HULL_POINTS,
    Polytope,
    approximate_safe_set,
    approximate_safe_set_unchecked,
    stretch_matrix,
)
from fmpc_shield.safe_set.keep_in import keep_in_rows

ARENA = KeepInEllipse((40.0, 0.0), (60.0, 45.0))


def _extent(poly, d, direction):
    """Largest t with d + t direction in the polytope."""
    ad = poly.A @ direction
    m = ad > 1e-12
    return float(np.min((poly.b[m] - poly.A[m] @ d) / ad[m])) if m.any() else np.inf


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --------------------------------------------------------------------------------------------
# stretch_matrix
# --------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-20, 20), min_size=4, max_size=4),
    st.floats(0.2, 8.0),
)
def test_stretch_matrix_structure(z, beta):
    z = np.asarray(z)
    Q = stretch_matrix(z, beta)
    zdot = np.array([z[2], z[3], 0.0, 0.0])
    assume(np.linalg.norm(zdot) > 1e-6)
    zhat = zdot / np.linalg.norm(zdot)
    np.testing.assert_allclose(Q, Q.T, atol=1e-14)
    # Eigen-structure R diag(1/beta^2, 1, 1, 1) R^T: zhat has eigenvalue 1/beta^2, its
    # complement eigenvalue 1; the unit level set reaches distance beta along zhat.
    np.testing.assert_allclose(Q @ zhat, zhat / beta**2, atol=1e-12)
    for v in np.linalg.svd(zhat[None])[2][1:]:
        np.testing.assert_allclose(Q @ v, v, atol=1e-12)
    x = beta * zhat
    assert abs(x @ Q @ x - 1.0) < 1e-12


def test_stretch_matrix_special_cases_and_errors():
    np.testing.assert_array_equal(stretch_matrix([1.0, 2.0, 0.0, 0.0], 3.0), np.eye(4))
    # third-order chain on two outputs: the direction is the velocity block [z3, z4] alone, in
    # the position block (the acceleration [z5, z6] has other units); none at hover
    z = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 4.0])
    Q = stretch_matrix(z, 2.0)
    zhat = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(Q @ zhat, zhat / 4.0, atol=1e-14)
    np.testing.assert_allclose(Q, np.diag([0.25, 1, 1, 1, 1, 1]), atol=1e-15)
    np.testing.assert_array_equal(stretch_matrix([1.0, 2.0, 0.0, 0.0, 5.0, 1.0], 2.0), np.eye(6))
    # one output, second order: F z = [z2, 0]
    np.testing.assert_allclose(stretch_matrix([0.0, -2.0], 2.0, output_dim=1), np.diag([0.25, 1]))
    with pytest.raises(ValueError, match="beta"):
        stretch_matrix(z, 0.0)
    with pytest.raises(TypeError, match="beta"):
        stretch_matrix(z, "3")
    with pytest.raises(ValueError, match="multiple of output_dim"):
        stretch_matrix(np.zeros(5), 3.0)
    with pytest.raises(ValueError, match="finite"):
        stretch_matrix([0.0, np.nan, 1.0, 1.0], 3.0)
    with pytest.raises(ValueError, match="1-D"):
        stretch_matrix(np.zeros((2, 2)), 3.0)


# --------------------------------------------------------------------------------------------
# the whole polytope lies in the safe set
# --------------------------------------------------------------------------------------------


@st.composite
def planar_scene(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    center = np.array([draw(st.floats(-20, 20)), draw(st.floats(-20, 20))])
    axes = np.array([draw(st.floats(20, 70)), draw(st.floats(15, 50))])
    angle = draw(st.floats(-np.pi, np.pi))
    arena = KeepInEllipse(center, axes, angle)
    r, th = draw(st.floats(0.0, 0.9)), draw(st.floats(-np.pi, np.pi))
    p = center + rotation(angle) @ (axes * r * np.array([np.cos(th), np.sin(th)]))
    speed = draw(st.sampled_from([0.0, 3.0, 8.0, 12.0]))
    heading = draw(st.floats(-np.pi, np.pi))
    z = np.array([p[0], p[1], speed * np.cos(heading), speed * np.sin(heading)])
    bars = [arena]
    for _ in range(draw(st.integers(0, 7))):
        kind = rng.integers(3)
        c = p + rng.uniform(-40, 40, 2)
        bar = random_obstacle(rng, kind, c, (1, 8), (1, 8), 15, (0.5, 4))
        if float(bar.h(z)) > 1e-3:
            bars.append(bar)
    rng.shuffle(bars)
    return z, bars, draw(st.floats(0.5, 6.0))


@settings(max_examples=40, deadline=None)
@given(planar_scene())
def test_polytope_inside_safe_set(scene):
    z, bars, beta = scene
    poly = approximate_safe_set(z, bars, beta)
    assert not poly.fallback.any()
    np.testing.assert_allclose(np.linalg.norm(poly.A, axis=1), 1.0, atol=1e-12)
    # The 24-facet hull contains the ellipse scaled by its smallest facet offset (0.987), so a
    # state at r <= 0.9 of the arena is inside the polytope.
    assert poly.contains(z)
    rng = np.random.default_rng(1)
    m = 20_000
    pts = np.concatenate(
        [z[:2] + rng.uniform(-130, 130, size=(m, 2)), rng.normal(scale=20.0, size=(m, 2))], axis=1
    )
    inside = pts[poly.contains(pts)]
    assert len(inside) > 20
    for bar in bars:
        assert np.all(bar.h(inside) >= -1e-8)


# --------------------------------------------------------------------------------------------
# the stretch: more room along the motion
# --------------------------------------------------------------------------------------------


def test_extent_along_motion_grows_with_beta():
    z = np.array([0.0, 0.0, 6.0, 0.0])
    bars = [ARENA, Circle((15.0, 8.0), 4.0), Circle((25.0, -9.0), 5.0), Circle((30.0, 3.0), 3.0)]
    zhat = np.array([1.0, 0.0, 0.0, 0.0])
    ext = [_extent(approximate_safe_set(z, bars, beta), z, zhat) for beta in (1.0, 3.0, 6.0)]
    assert ext[0] < ext[1] < ext[2]
    assert ext[0] > 0.0


# --------------------------------------------------------------------------------------------
# reach
# --------------------------------------------------------------------------------------------


def test_reach_drops_only_far_rows():
    z = np.array([10.0, 0.0, 6.0, 1.0])
    bars = [ARENA, Circle((30.0, 0.0), 5.0), Circle((-10.0, 30.0), 4.0), Circle((18.0, -9.0), 3.0)]
    full = approximate_safe_set(z, bars)
    dist = full.h(z)
    for reach in (5.0, 15.0, 40.0, 1e3):
        cut = approximate_safe_set(z, bars, reach=reach)
        keep = dist <= reach
        np.testing.assert_array_equal(cut.A, full.A[keep])
        np.testing.assert_array_equal(cut.b, full.b[keep])
        np.testing.assert_array_equal(cut.source, full.source[keep])
    assert approximate_safe_set(z, bars, reach=1e3).num_rows == full.num_rows
    assert approximate_safe_set(z, bars, reach=15.0).num_rows < full.num_rows


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), reach=st.floats(1.0, 80.0), near=st.floats(1.0, 80.0))
def test_the_reaches_keep_the_rows_of_their_rule_in_order(seed, reach, near):
    """Keep-outs first, then each keep-in's facets, in the order of the barriers; with
    ``reach`` and ``position_reach`` exactly the rows within both (every row here is on the
    position alone), their sources and fallback flags with them."""
    rng = np.random.default_rng(seed)
    z = np.array([*rng.uniform(-5.0, 5.0, 2), *rng.uniform(-6.0, 6.0, 2)])
    bars = [KeepInEllipse((0.0, 0.0), (60.0, 45.0), rng.uniform(-0.5, 0.5))]
    for _ in range(rng.integers(0, 6)):
        c = rng.uniform(-40.0, 40.0, 2)
        if np.linalg.norm(c - z[:2]) > 12.0:
            bars.insert(rng.integers(0, len(bars) + 1), random_obstacle(
                rng, rng.integers(3), c, (1.0, 5.0), (1.0, 5.0), 4.0, (0.5, 2.0)))  # fmt: skip
    bars.append(KeepInEllipse(z[:2] + rng.uniform(-1.0, 1.0, 2), (30.0, 20.0), 0.3))
    full = approximate_safe_set(z, bars)
    kinds = [bars[i].keep_in for i in full.source]
    assert kinds == sorted(kinds)  # keep-outs, then keep-ins
    assert np.all(np.diff(full.source[np.array(kinds, dtype=bool)]) >= 0)
    dist = full.h(z)
    keep = (dist <= reach) & (dist <= near)
    cut = approximate_safe_set(z, bars, reach=reach, position_reach=near)
    for name in ("A", "b", "source", "fallback"):
        assert getattr(cut, name).tobytes() == getattr(full, name)[keep].tobytes(), name


# --------------------------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------------------------


def test_approximate_safe_set_errors():
    z = np.array([0.0, 0.0, 6.0, 0.0])
    ok = [ARENA, Circle((30.0, 0.0), 5.0)]
    with pytest.raises(ValueError, match="z is inside keep-out barrier 2"):
        approximate_safe_set(z, [ARENA, Circle((30.0, 0.0), 5.0), Circle((1.0, 0.0), 2.0)])
    with pytest.raises(ValueError, match="z is inside keep-out barrier 1"):
        approximate_safe_set(z, [ARENA, Capsule((-1.0, -1.0), (1.0, 1.0), 1.0)])
    with pytest.raises(ValueError, match="z is outside keep-in barrier 0"):
        approximate_safe_set(np.array([-30.0, 0.0, 1.0, 0.0]), ok)
    with pytest.raises(ValueError, match="beta"):
        approximate_safe_set(z, ok, beta=-1.0)
    with pytest.raises(ValueError, match="reach"):
        approximate_safe_set(z, ok, reach=0.0)
    with pytest.raises(ValueError, match="hull_points"):
        approximate_safe_set(z, ok, hull_points=1)
    with pytest.raises(TypeError, match="hull_points"):
        approximate_safe_set(z, ok, hull_points=7.0)
    with pytest.raises(ValueError, match="finite"):
        approximate_safe_set([0.0, np.inf, 6.0, 0.0], ok)
    with pytest.raises(ValueError, match="1-D"):
        approximate_safe_set(np.zeros((1, 4)), ok)
    with pytest.raises(ValueError, match="non-empty"):
        approximate_safe_set(z, [])
    with pytest.raises(TypeError, match="sequence"):
        approximate_safe_set(z, ARENA)
    with pytest.raises(TypeError, match="sequence"):
        approximate_safe_set(z, {ARENA})
    with pytest.raises(TypeError, match=r"barriers\[1\] must be a Barrier"):
        approximate_safe_set(z, [ARENA, (30.0, 0.0, 5.0)])
    moving = MovingBarrier(Circle((30.0, 0.0), 2.0), (30.0, 10.0), 8.0)
    with pytest.raises(TypeError, match=r"MovingBarrier: pass \.at\(t\)"):
        approximate_safe_set(z, [ARENA, moving])
    with pytest.raises(ValueError, match=r"barriers\[0\]"):
        approximate_safe_set(z[:3], [KeepInEllipsoid(np.eye(4) / 100.0, np.zeros(4))], output_dim=1)
    with pytest.raises(ValueError, match="multiple of output_dim"):
        approximate_safe_set(np.zeros(5) + 1.0, [Circle((30.0, 0.0), 5.0)])
    with pytest.raises(ValueError, match=r"barriers\[0\] \(KeepInEllipse\) reads z\[:2\]"):
        approximate_safe_set([1.0], [ARENA], output_dim=1)
    with pytest.raises(ValueError, match=r"barriers\[1\] \(Capsule\).*dimension >= 2, got 1"):
        approximate_safe_set(
            [1.0], [KeepInEllipsoid([[0.01]], [0.0]), Capsule((5, 0), (6, 0), 1)], output_dim=1
        )

    class Band(Barrier):  # a keep-in barrier that is not an ellipsoid
        keep_in = True

        def h(self, z):
            return 1.0 - np.asarray(z)[..., 1] ** 2

        def grad(self, z):
            return np.zeros_like(z)

        def hess(self, z):
            return np.zeros(np.shape(z) + (np.shape(z)[-1],))

    # an unsupported kind: the dispatch's uniform error, naming the type and the capability
    with pytest.raises(UnsupportedBarrierError, match=r"keep-in facets \(eq\. 10\).*Band") as err:
        approximate_safe_set(z, [Circle((30.0, 0.0), 5.0), Band()])
    assert isinstance(err.value, TypeError) and err.value.barrier_type is Band
    assert err.value.capability == "keep-in facets (eq. 10)"
    assert {"KeepInEllipse", "KeepInEllipsoid"} <= set(err.value.supported)


def test_position_only_state_and_no_motion():
    """n = 2 (order 1: no velocity block) and F z = 0 (beta ignored) both work."""
    z2 = np.array([0.0, 0.0])
    poly = approximate_safe_set(z2, [ARENA, Circle((10.0, 0.0), 2.0)], output_dim=2)
    assert poly.dim == 2 and poly.contains(z2)
    z = np.array([0.0, 0.0, 0.0, 0.0])
    a = approximate_safe_set(z, [Circle((10.0, 3.0), 2.0)], beta=1.0)
    b = approximate_safe_set(z, [Circle((10.0, 3.0), 2.0)], beta=6.0)
    np.testing.assert_array_equal(a.A, b.A)
    # beta = 1: the contact is the Euclidean closest point of the circle
    c = np.array([10.0, 3.0])
    p_near = c - 2.0 * c / np.linalg.norm(c)
    np.testing.assert_allclose(a.A[0, :2], c / np.linalg.norm(c), atol=1e-12)
    np.testing.assert_allclose(a.b[0], a.A[0, :2] @ p_near, atol=1e-10)


# --------------------------------------------------------------------------------------------
# the Polytope built without re-validation
# --------------------------------------------------------------------------------------------


def test_safe_set_polytope_equals_the_validated_one_and_owns_its_arrays():
    """The polytope ``approximate_safe_set`` builds without re-validation equals the one the
    validating constructor builds from the same rows (values, dtypes, strides), read-only;
    with only a keep-in barrier it does not share the memoised facets."""
    rng = np.random.default_rng(8)
    scene = [ARENA, Circle((30.0, 5.0), 4.0), Ellipse((55.0, -8.0), (5.0, 2.0), 0.4)]
    for k in range(20):
        z = np.array([rng.uniform(0, 20), rng.uniform(-20, 20), *rng.normal(0, 5, 2)])
        for bars, reach in ((scene, None), (scene, 15.0), ([ARENA], None)):
            poly = approximate_safe_set(z, bars, 3.0, reach=reach)
            ref = Polytope(poly.A, poly.b, poly.source, poly.fallback)
            for name in ("A", "b", "source", "fallback"):
                got, want = getattr(poly, name), getattr(ref, name)
                assert _same_array(got, want) and got.strides == want.strides
                assert not got.flags.writeable
    poly = approximate_safe_set(np.array([40.0, 0.0, 1.0, 0.0]), [ARENA], 3.0)
    assert not np.shares_memory(poly.A, keep_in_rows(ARENA, 4, DEFAULT_HULL_POINTS)[0])


@settings(max_examples=30, deadline=None)
@given(planar_scene(), st.sampled_from([None, 10.0, 40.0]))
def test_unchecked_entry_gives_the_checked_polytope(scene, reach):
    """``approximate_safe_set_unchecked`` (trusted arguments, for a filter that validated
    them) builds the polytope ``approximate_safe_set`` does, bit for bit."""
    z, bars, beta = scene
    poly = approximate_safe_set(z, bars, beta, reach=reach)
    fast = approximate_safe_set_unchecked(z, tuple(bars), beta, reach=reach)
    for name in ("A", "b", "source", "fallback"):
        assert _same_array(getattr(fast, name), getattr(poly, name))
    empty = approximate_safe_set_unchecked(z, (), beta)  # nothing to avoid: no rows
    assert empty.num_rows == 0 and empty.dim == z.size and empty.contains(z)


@settings(max_examples=40, deadline=None)
@given(planar_scene(), st.sampled_from([None, 10.0]), st.booleans())
def test_the_fused_quadratic_rows_are_the_stages_rows(scene, reach, inside):
    """A scene whose keep-outs are all quadratic gets its rows from one compiled call
    (``row_kernels.quadratic_rows``, taken when the caller has checked the keep-ins): the same
    rows bit for bit, and the same error for a state inside a keep-out, as the stages one by
    one (``stretch``, the contacts, ``assemble``: the path a caller that has not checked them
    takes)."""
    import fmpc_shield.safe_set.approximation as approximation

    z, bars, beta = scene
    keep_outs = [b for b in bars if not b.keep_in]
    assume(keep_outs and all(isinstance(b, (Circle, Ellipse)) for b in keep_outs))
    if inside:  # move z to a keep-out's centre: no safe set
        z = np.concatenate([keep_outs[0].center, z[2:]])
    fused, calls = approximation.quadratic_rows, []

    def counted(*args):
        calls.append(1)
        return fused(*args)

    approximation.quadratic_rows = counted
    try:
        outcomes = []
        for checked in (True, False):
            try:
                poly = approximate_safe_set_unchecked(z, tuple(bars), beta, reach=reach,
                                                      keep_in_checked=checked)  # fmt: skip
                outcomes.append(
                    tuple(getattr(poly, f).tobytes() for f in ("A", "b", "source", "fallback"))
                )
            except NoSafeSetError as exc:
                outcomes.append(str(exc))
    finally:
        approximation.quadratic_rows = fused
    assert len(calls) == 1  # the fused path ran, the stages' path did not call it
    assert outcomes[0] == outcomes[1]
    assert isinstance(outcomes[0], str) == inside
