"""The input set of the FMPC filters: the image of the input box, and parallelepipeds.

Independent truth: the model's own input box and flat maps, by sampling.
"""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mpc_truth import HYP, MODEL
from oracles import car_states as states
from oracles import flat_state

from fmpc_shield.qp.input_set import InputSet, Parallelepiped


# ------------------------------------------------------------------------------ input set
@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_input_set_is_the_image_of_the_input_box(x, seed):
    """Inputs in the box map into V(z) and back; V's vertices are the box's corners."""
    rng = np.random.default_rng(seed)
    z = MODEL.to_flat(x)
    inputs = InputSet.at(MODEL, z)
    lo, hi = MODEL.input_lower, MODEL.input_upper
    assert inputs.box is not None
    u = lo + rng.uniform(size=(300, 2)) * (hi - lo)
    v = MODEL.flat_input(np.broadcast_to(x, (300, 4)), u)
    tol = 1e-9 * (1 + np.abs(inputs.g))
    assert np.all(v @ inputs.H.T <= inputs.g + tol)
    w = v @ inputs.box.M.T
    span = inputs.box.hi - inputs.box.lo
    assert np.all((w >= inputs.box.lo - 1e-9 * span) & (w <= inputs.box.hi + 1e-9 * span))
    # Flat inputs around V: those inside map back into the box, those outside out of it.
    centre = inputs.vertices.mean(axis=0)
    v = centre + rng.uniform(-1.5, 1.5, size=(300, 2)) * np.ptp(inputs.vertices, axis=0)
    slack = inputs.g - v @ inputs.H.T
    back = MODEL.physical_input(np.broadcast_to(z, (300, 4)), v)
    inside = np.all((back >= lo) & (back <= hi), axis=1)
    clear = np.min(np.abs(slack), axis=1) > 1e-7 * (1 + np.abs(inputs.g).max())
    np.testing.assert_array_equal(inside[clear], np.all(slack >= 0.0, axis=1)[clear])
    corners = MODEL.physical_input(np.broadcast_to(z, (4, 4)), inputs.vertices)
    expect = {(a, b) for a in (lo[0], hi[0]) for b in (lo[1], hi[1])}
    assert {tuple(np.round(c, 9)) for c in corners} == {tuple(np.round(e, 9)) for e in expect}


def test_input_set_of_a_general_polytope():
    tri = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    inputs = InputSet.from_polytope(tri, np.ones(3))
    assert inputs.box is None
    got = sorted(map(tuple, np.round(inputs.vertices, 12)))
    assert got == sorted([(1.0, 1.0), (1.0, -2.0), (-2.0, 1.0)])
    half = InputSet.from_polytope(np.array([[1.0, 0.0], [0.0, 1.0]]), np.ones(2))
    assert half.vertices.shape == (1, 2)  # one corner of an unbounded set ...
    line = InputSet.from_polytope(np.array([[1.0, 0.0]]), np.ones(1))
    assert line.vertices.shape == (0, 2)  # ... and none with fewer rows than dimensions


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_parallelepiped_is_the_input_polytope(x, seed):
    z = flat_state(x)
    H, g = MODEL.input_polytope(z)
    box = Parallelepiped.from_polytope(H, g)
    assert box is not None
    rng = np.random.default_rng(seed)
    s = x[3]
    v = rng.uniform(-3, 3, size=(400, 2)) * 10.0 * s  # around the polytope
    in_rows = np.all(v @ H.T <= g, axis=1)
    w = v @ box.M.T
    in_box = np.all((w >= box.lo) & (w <= box.hi), axis=1)
    near = np.min(np.abs(v @ H.T - g) / np.linalg.norm(H, axis=1), axis=1) < 1e-9 * s**3
    assert np.array_equal(in_rows[~near], in_box[~near])
    np.testing.assert_allclose(box.T @ box.M, np.eye(2), atol=1e-12)
    # The car's rows (the speed and the curvature's) are orthogonal, both of norm s: not unit.
    cos = (box.M[0] @ box.M[1]) / np.prod(np.linalg.norm(box.M, axis=1))
    assert box.orthogonal and abs(cos) <= 1e-12 and not box.orthonormal
    verts = box.vertices()
    assert verts.shape == (4, 2)
    slack = g - verts @ H.T
    assert np.all(slack >= -1e-9 * (1 + np.abs(g)))
    assert np.all(np.sum(np.abs(slack) <= 1e-9 * (1 + np.abs(g)), axis=1) == 2)  # vertices
    # Not parallelepipeds: a triangle, unpaired rows, dependent pairs, an empty box.
    tri = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    assert Parallelepiped.from_polytope(tri, np.ones(3)) is None
    skew = np.array([[1.0, 0.0], [-1.0, 0.1], [0.0, 1.0], [0.0, -1.0]])
    assert Parallelepiped.from_polytope(skew, np.ones(4)) is None
    dep = np.array([[1.0, 0.0], [-1.0, 0.0], [2.0, 0.0], [-2.0, 0.0]])
    assert Parallelepiped.from_polytope(dep, np.ones(4)) is None
    empty = np.vstack([np.eye(2), -np.eye(2)])
    assert Parallelepiped.from_polytope(empty, np.array([1.0, 1.0, -2.0, 0.0])) is None
    # Scaled opposite rows: -2 x <= 4 is x >= -2.
    box2 = Parallelepiped.from_polytope(np.vstack([np.eye(2), -2 * np.eye(2)]), np.full(4, 4.0))
    np.testing.assert_allclose(box2.lo, [-2.0, -2.0])
    np.testing.assert_allclose(box2.hi, [4.0, 4.0])


@pytest.mark.parametrize("m", [1, 3])
def test_parallelepiped_in_other_dimensions(m):
    rng = np.random.default_rng(m)
    M = rng.normal(size=(m, m)) + 2 * np.eye(m)
    lo, hi = -rng.uniform(0.5, 2, m), rng.uniform(0.5, 2, m)
    scale = rng.uniform(0.5, 3, m)  # the opposite rows scaled: -c M_i v <= c (-lo_i)
    H = np.vstack([M, -scale[:, None] * M])
    g = np.concatenate([hi, -scale * lo])
    perm = rng.permutation(2 * m)
    box = Parallelepiped.from_polytope(H[perm], g[perm])
    assert box is not None
    v = rng.normal(size=(2000, m)) * 3
    in_rows = np.all(v @ H.T <= g, axis=1)
    w = v @ box.M.T
    assert np.array_equal(in_rows, np.all((w >= box.lo) & (w <= box.hi), axis=1))
    verts = box.vertices()
    assert verts.shape == (2**m, m)
    assert np.all(verts @ H.T <= g + 1e-9)
    assert Parallelepiped.from_polytope(np.vstack([M, M]), np.ones(2 * m)) is None
    # Orthogonal rows of any norms (a rotation's rows scaled) are flagged, and only they are.
    assert box.orthogonal == (m == 1)  # a random M has no orthogonal rows; one row is alone
    Q, _ = np.linalg.qr(M)
    rows = Q * rng.uniform(0.5, 3, m)[:, None]
    ortho = Parallelepiped.from_polytope(np.vstack([rows, -rows]), np.ones(2 * m))
    assert ortho.orthogonal and not ortho.orthonormal  # the scales are not 1
    rows[0] += 1e-9 * rows[-1] if m > 1 else 0.0  # a tilt far above rounding
    tilted = Parallelepiped.from_polytope(np.vstack([rows, -rows]), np.ones(2 * m))
    assert tilted.orthogonal == (m == 1)
