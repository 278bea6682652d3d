"""The compiled kernels against independent truth, and their on-disk cache.

* the quadratic contact kernel in 3-D (spheres and ellipsoids, a metric coupling the position
  with the velocity, as a quadrotor's stretched ellipsoid does): KKT conditions and SLSQP on
  eq. 9, and the rows' separation by sampling;
* the small-matrix helpers (Jacobi eigensystem, Gauss-Jordan inverse) against numpy;
* the ellipse dual bounds against dense boundary sampling;
* the parallelepiped test for ``m = 3``;
* the cache: a module in a folder the process cannot write caches to the user's cache
  folder (``XDG_CACHE_HOME``) and a second process loads it instead of compiling.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import random_spd
from scipy.optimize import minimize

from fmpc_shield.barriers.ellipse_distance import dual_bound, ellipse_row
from fmpc_shield.qp.input_set import InputSet, _inverse
from fmpc_shield.safe_set.quadratic_contacts import (
    _jacobi_eigh,
    quadratic_contacts,
    quadratic_forms,
)

ROOT = Path(__file__).resolve().parents[2]


def _spd(rng, n, cond=30.0):
    return random_spd(rng, n, cond)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 5), coupled=st.booleans())
def test_3d_contacts_satisfy_kkt_and_match_slsqp(seed, k, coupled):
    rng = np.random.default_rng(seed)
    n, dp = 6, 3  # z = [p, v], p in 3-D
    d = np.concatenate([rng.uniform(-5, 5, dp), rng.uniform(-4, 4, dp)])
    Q = _spd(rng, n) if coupled else np.diag(np.r_[rng.uniform(0.2, 2.0, dp), np.ones(dp)])
    centers, E, scale = [], [], []
    for _ in range(k):
        u = rng.normal(size=dp)
        W = _spd(rng, dp, cond=8.0) / rng.uniform(1.0, 16.0)  # semi-axes 1 to 4 * sqrt(8)
        reach = 1.0 / np.sqrt(np.linalg.eigvalsh(W)[0])
        centers.append(d[:dp] + (reach + rng.uniform(0.1, 10.0)) * u / np.linalg.norm(u))
        E.append(W)
        scale.append(rng.uniform(0.5, 3.0))
    centers, E, scale = np.array(centers), np.array(E), np.array(scale)
    z_star, lam, A, b, fallback, inside, _ = quadratic_contacts(d, Q, centers, E, scale, 50)
    assert inside == -1 and not fallback.any()
    for j in range(k):
        e = z_star[j, :dp] - centers[j]
        h = scale[j] * (e @ E[j] @ e - 1.0)
        grad = np.zeros(n)
        grad[:dp] = 2.0 * scale[j] * E[j] @ e
        pull = 2.0 * Q @ (z_star[j] - d)
        assert abs(h) <= 1e-9 * scale[j] and lam[j] > 0.0
        assert np.linalg.norm(pull + lam[j] * grad) <= 1e-8 * max(1.0, np.linalg.norm(pull))
        assert abs(np.linalg.norm(A[j]) - 1.0) <= 1e-12 and b[j] - A[j] @ d > 0.0
        np.testing.assert_allclose(A[j], pull / np.linalg.norm(pull), atol=1e-9)
        # SLSQP on eq. 9 from the kernel's answer and from d finds nothing better.
        best = np.inf

        def on_boundary(x, j=j):
            return (x[:dp] - centers[j]) @ E[j] @ (x[:dp] - centers[j]) - 1.0

        for x0 in (z_star[j] + rng.normal(scale=0.3, size=n), d + 0.5 * (z_star[j] - d)):
            res = minimize(
                lambda x: (x - d) @ Q @ (x - d),
                x0,
                constraints=[{"type": "eq", "fun": on_boundary}],
                method="SLSQP",
                options={"ftol": 1e-14, "maxiter": 500},
            )
            if res.success:
                best = min(best, res.fun)
        ours = (z_star[j] - d) @ Q @ (z_star[j] - d)
        assert ours <= best * (1.0 + 1e-7) + 1e-10
        # Every point of the barrier violates its row (sampled on the boundary, and inside).
        w, V = np.linalg.eigh(E[j])
        u = rng.normal(size=(400, dp))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        pts = centers[j] + (u * rng.uniform(0, 1, (400, 1)) ** (1 / 3) / np.sqrt(w)) @ V.T
        assert np.all(pts @ A[j, :dp] >= b[j] - 1e-9 * (1.0 + np.abs(pts).max()))
    q = quadratic_forms(d, centers, E)
    np.testing.assert_allclose(q, np.einsum("ki,kij,kj->k", d[:dp] - centers, E, d[:dp] - centers))


def test_contact_kernel_reports_the_first_barrier_it_starts_in():
    d = np.zeros(6)
    centers = np.array([[5.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.2, 0.0, 0.0]])
    E = np.array([np.eye(3)] * 3)
    out = quadratic_contacts(d, np.eye(6), centers, E, np.ones(3), 50)
    assert out[5] == 1 and out[6] == pytest.approx(0.25)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([2, 3, 4]))
def test_small_matrix_helpers_against_numpy(seed, n):
    rng = np.random.default_rng(seed)
    M = _spd(rng, n, cond=rng.uniform(1.0, 1e6))
    s, U = np.empty(n), np.empty((n, n))
    _jacobi_eigh(M.copy(), U, s)
    np.testing.assert_allclose(np.sort(s), np.linalg.eigvalsh(M), rtol=1e-12, atol=1e-12 * s.max())
    np.testing.assert_allclose(U @ np.diag(s) @ U.T, M, atol=1e-12 * s.max())
    np.testing.assert_allclose(U.T @ U, np.eye(n), atol=1e-13)
    G = rng.normal(size=(n, n))
    inv, det = _inverse(G)
    np.testing.assert_allclose(inv @ G, np.eye(n), atol=1e-9 * np.linalg.cond(G))
    assert det == pytest.approx(abs(np.linalg.det(G)), rel=1e-10)


@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(0.5, 20.0),
    ratio=st.floats(0.05, 1.0),
    angle=st.floats(-np.pi, np.pi),
    r=st.floats(0.0, 40.0),
    phi=st.floats(-np.pi, np.pi),
)
def test_dual_bounds_against_dense_sampling(a, ratio, angle, r, phi):
    """Distance to the boundary: a lower bound, tight; farthest point: an upper bound, tight."""
    b = a * ratio
    c, s = np.cos(angle), np.sin(angle)
    Rot = np.array([[c, -s], [s, c]])
    E = Rot @ np.diag([1 / a**2, 1 / b**2]) @ Rot.T
    row = ellipse_row(np.zeros(2), E, False, "test")
    point = r * np.array([np.cos(phi), np.sin(phi)])
    q = (point[0] + 1j * point[1]) * (row[2] + 1j * row[3])
    q0, q1 = abs(q.real), abs(q.imag)
    a0, a1 = row[4], row[5]
    near = dual_bound(q0, q1, a0, a1, a0**2, a1**2, row[13], 1.0)
    far = dual_bound(q0, q1, a0, a1, -(a0**2), -(a1**2), row[14], -1.0)
    t = np.linspace(0.0, 2.0 * np.pi, 200_001)
    boundary = (Rot @ np.array([a * np.cos(t), b * np.sin(t)])).T
    dist = np.linalg.norm(boundary - point, axis=1)
    # the nearest boundary point, refined between the samples beside the nearest one: on the
    # boundary a sample grid alone overstates the distance by up to half its spacing
    i = int(np.argmin(dist))
    t_fine = np.linspace(t[max(i - 1, 0)], t[min(i + 1, t.size - 1)], 20_001)
    fine = (Rot @ np.array([a * np.cos(t_fine), b * np.sin(t_fine)])).T
    d = min(dist.min(), float(np.linalg.norm(fine - point, axis=1).min()))
    scale = 1.0 + a
    assert near <= dist.min() + 1e-9 * scale and near >= d - 1e-6 * scale
    assert far >= dist.max() - 1e-9 * scale and far <= dist.max() + 1e-6 * scale


def test_parallelepiped_in_three_dimensions():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(3, 3))
    lo, hi = -rng.uniform(1, 2, 3), rng.uniform(1, 2, 3)
    scale = rng.uniform(0.5, 2.0, 3)
    H = np.vstack([M, -scale[:, None] * M])[[0, 3, 1, 4, 2, 5]]
    g = np.concatenate([hi, -lo * scale])[[0, 3, 1, 4, 2, 5]]
    inputs = InputSet.from_polytope(H, g)
    assert inputs.box is not None
    np.testing.assert_allclose(inputs.box.T @ inputs.box.M, np.eye(3), atol=1e-12)
    assert inputs.vertices.shape == (8, 3)
    assert np.all(inputs.vertices @ H.T <= g + 1e-9)
    assert np.sum(np.isclose(inputs.vertices @ H.T, g, atol=1e-9)) == 8 * 3  # 3 facets each


_MODULE = """
from fmpc_shield._jit import kernel

@kernel
def triple(x):
    return 3.0 * x
"""
_RUN = """
import json, sys
sys.path.insert(0, sys.argv[1])
import cached_module
value = cached_module.triple(2.0)
stats = cached_module.triple.stats
print(json.dumps({"value": value, "hits": sum(stats.cache_hits.values()),
                  "misses": sum(stats.cache_misses.values())}))
"""


def test_cache_of_a_read_only_install_goes_to_the_user_cache(tmp_path):
    """A kernel in a folder where no cache can be written beside it (here its ``__pycache__``
    is a file: a folder cannot be made there, even by root): numba's cache goes to
    ``$XDG_CACHE_HOME/numba``, and a second process loads it (a cache hit, no compile)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "cached_module.py").write_text(textwrap.dedent(_MODULE))
    (site / "__pycache__").write_text("not a folder\n")
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(cache), PYTHONPATH=str(ROOT))
    runs = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", _RUN, str(site)], env=env, text=True,
                              capture_output=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    first, second = runs
    assert first["value"] == second["value"] == 6.0
    assert first["misses"] == 1 and second["hits"] == 1 and second["misses"] == 0
    assert list((cache / "numba").rglob("*.nbi"))  # the index went to the user cache


def test_cache_falls_back_to_the_temporary_folder(tmp_path):
    """Neither beside the module nor in the user cache folder (a file where the folder would
    be): the kernel's cache goes to ``fmpc_shield-numba-<user>`` in the temporary folder."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "cached_module.py").write_text(textwrap.dedent(_MODULE))
    (site / "__pycache__").write_text("not a folder\n")
    blocked = tmp_path / "blocked"
    blocked.write_text("not a folder\n")
    temp = tmp_path / "tmp"
    temp.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(blocked), TMPDIR=str(temp), PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", _RUN, str(site)], env=env, text=True,
                          capture_output=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["value"] == 6.0
    (folder,) = temp.glob("fmpc_shield-numba-*")
    assert list(folder.rglob("*.nbi"))
