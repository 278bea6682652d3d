"""The row pruner of the FMPC filters: which CBF rows can bind, from which step.

Independent truth: direct simulation of the flat dynamics under sampled input sequences
(``oracles.simulate``).
"""

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from mpc_truth import DT, HYP, MODEL, random_rows
from oracles import car_states as states
from oracles import chain, flat_state, simulate

from fmpc_shield.filters.fmpc import MPCParams
from fmpc_shield.qp.input_set import InputSet
from fmpc_shield.qp.pruning import START_LEVELS, RowPruner
from fmpc_shield.qp.reach import prune_distance


# ------------------------------------------------------------------------------ row pruner
@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1), horizon=st.sampled_from([1, 7, 30, 50, 50]))
def test_row_pruner_worst_case_is_attained_and_never_undercut(x, seed, horizon):
    z = flat_state(x)
    p = MPCParams(horizon=horizon)
    Fd, Gd = chain(DT)
    pruner = RowPruner(Fd, Gd, p.alpha, horizon, p.xi_max, DT)
    rng = np.random.default_rng(seed)
    A, b = random_rows(rng, z, 6, far=60.0)
    inputs = InputSet.at(MODEL, z)
    verts = inputs.vertices
    worst = pruner.worst_case(z, A, b, verts)  # (r, N)
    for i in rng.choice(A.shape[0], size=3, replace=False):
        a = A[i]
        for k in sorted({0, horizon - 1, int(rng.integers(0, horizon))}):
            # The minimising sequence: v_{k-p} = the vertex maximising a^T M_p u, by simulation.
            v = np.zeros((horizon, 2))
            for j in range(k + 1):
                lag = k - j
                Mp = np.linalg.matrix_power(Fd, lag) @ Gd
                if lag:
                    Mp = Mp - (1 - p.alpha) * np.linalg.matrix_power(Fd, lag - 1) @ Gd
                v[j] = verts[np.argmax(verts @ (Mp.T @ a))]
            h = b[i] - simulate(z, v) @ a
            assert h[k + 1] - (1 - p.alpha) * h[k] == pytest.approx(worst[i, k], abs=1e-8)
    # Random admissible sequences (vertices and interior points) never go below the worst case.
    corners = rng.integers(0, 4, size=(12, horizon))
    mix = rng.uniform(size=(12, horizon, 4))
    mix /= mix.sum(axis=2, keepdims=True)
    first = pruner.first_binding_step(z, A, b, verts)
    before = np.arange(horizon)[None, :] < first[:, None]  # (r, N): steps that cannot bind
    for v in [verts[c] for c in corners] + [m @ verts for m in mix]:
        assert np.all(v @ inputs.H.T <= inputs.g + 1e-9 * (1 + np.abs(inputs.g)))
        h = b[None, :] - simulate(z, v) @ A.T  # (N + 1, r)
        c = (h[1:] - (1 - p.alpha) * h[:-1]).T  # (r, N)
        assert np.all(c >= worst - 1e-8 * (1 + np.abs(worst)))
        # Every step before a row's first binding step holds with the largest slack.
        assert np.all(c[before] >= p.xi_max - 1e-8)
    event(f"pruned {int((first == horizon).sum())} of {first.size}")


@HYP
@given(x=states, seed=st.integers(0, 2**31 - 1))
def test_row_pruner_prunes_what_prune_distance_prunes(x, seed):
    z = flat_state(x)
    p = MPCParams()
    Fd, Gd = chain(DT)
    inputs = InputSet.at(MODEL, z)
    reach = prune_distance(z, inputs.H, inputs.g, output_dim=2, order=2, params=p)
    pruner = RowPruner(Fd, Gd, p.alpha, p.horizon, p.xi_max, p.dt)
    assert pruner.reach(z, inputs) == reach
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(20, 4))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = A @ z + reach * (1.0 + rng.uniform(0, 0.5, 20))  # every row beyond the reach
    assert np.all(pruner.first_binding_step(z, A, b, inputs.vertices) == p.horizon)
    assert pruner.prune(z, A, b, inputs).num_rows == 0


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("levels", [None, START_LEVELS])
def test_prune_keeps_each_row_from_its_rounded_first_binding_step(seed, levels):
    rng = np.random.default_rng(seed)
    N = 50
    Fd, Gd = chain(DT)
    z = flat_state(np.array([0.0, 0.0, rng.uniform(-3, 3), rng.uniform(3, 12)]))
    A, b = random_rows(rng, z, 30, far=40.0)
    inputs = InputSet.at(MODEL, z)
    pruner = RowPruner(Fd, Gd, 0.8, N, 5.0, DT, start_levels=levels)
    rows = pruner.prune(z, A, b, inputs)
    first = pruner.first_binding_step(z, A, b, inputs.vertices)
    level = 1 if levels is None else -(-N // levels)
    kept = [int(np.flatnonzero(np.equal(A, a).all(axis=1))[0]) for a in rows.A]
    assert sorted(kept) == np.flatnonzero(first < N).tolist()
    assert list(rows.starts) == sorted(rows.starts)
    for i, start in zip(kept, rows.starts, strict=True):
        assert start % level == 0 and start <= first[i] < start + level
    order = [first[i] // level for i in kept]
    assert order == sorted(order)  # stable: the kept rows in their order within a level
    everything = RowPruner(Fd, Gd, 0.8, N, 5.0, DT, enabled=False)
    assert everything.reach(z, inputs) is None
    plain = everything.prune(z, A, b, inputs)
    assert plain.num_rows == 30 and plain.starts == (0,) * 30
    no_vertices = InputSet(inputs.H, inputs.g, None, np.zeros((0, 2)))
    assert pruner.prune(z, A, b, no_vertices).starts == (0,) * 30
    assert pruner.reach(z, no_vertices) is None


def test_row_pruner_validates_its_arguments():
    Fd, Gd = chain(DT)
    with pytest.raises(ValueError, match="alpha"):
        RowPruner(Fd, Gd, 0.0, 10, 5.0, DT)
    with pytest.raises(ValueError, match="xi_max"):
        RowPruner(Fd, Gd, 0.8, 10, -1.0, DT)
    with pytest.raises(TypeError, match="horizon"):
        RowPruner(Fd, Gd, 0.8, 2.5, 5.0, DT)
    with pytest.raises(ValueError, match="dt"):
        RowPruner(Fd, Gd, 0.8, 10, 5.0, 0.0)
