"""The quadrotor's FMPC-CBF filter in closed loop: safe, within its limits, and reproducible.

Independent truth: the plant flown by its own step behind the shield, the barriers' own ``h``
and the thrust and tilt recomputed from the flat acceleration (``oracles.thrust_and_tilt``)
at every step; a pickled filter and the batch path of the flat maps, bit for bit.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from oracles import thrust_and_tilt
from plants import quad_flat_state as random_flat_state
from plants import quad_scene as random_scene

from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.quadrotor import Quadrotor
from fmpc_shield.shield import Shield

MODEL = Quadrotor()
DT = 0.05
C_MIN, C_MAX = MODEL.thrust_range


# ------------------------------------------------------------------------------ closed loop
def test_the_shielded_quadrotor_stays_safe_and_within_its_limits():
    rng = np.random.default_rng(7)
    scene = random_scene(rng, 5)
    shield = Shield(MODEL, DT)
    x = MODEL.hover(random_flat_state(rng, scene)[:3])
    solved = 0
    for _ in range(160):
        u_nom = rng.uniform(MODEL.input_lower, MODEL.input_upper)
        out = shield.step(x, u_nom, scene)
        assert np.all(out.u >= MODEL.input_lower) and np.all(out.u <= MODEL.input_upper)
        assert out.certified
        solved += out.status == FilterStatus.OPTIMAL
        x = out.next_state if out.next_state is not None else MODEL.step(x, out.u, DT)
        z = MODEL.to_flat(x)
        assert all(float(b.h(z)) >= 0.0 for b in scene)
        c, tilt = thrust_and_tilt(z[6:])
        assert C_MIN <= c <= C_MAX and tilt <= MODEL.tilt_max + 1e-9
        assert math.isclose(x[8], c, rel_tol=1e-12)
    # committed trajectories let the quadrotor fly closer to the barriers than the one-step
    # gate (least h 0.23 against 0.52 here), where more QPs are infeasible (handled: the plan's
    # tail); 98 of 160 solved with seed 7
    assert solved > 90
    assert shield.filter.backend.counts.fallback <= 2


def test_a_pickled_quadrotor_filter_continues_bit_identically():
    """The working set's first guess (the last plan) is plain data: a copy continues as the
    original does, and a reset filter as a fresh one."""
    rng = np.random.default_rng(3)
    scene = random_scene(rng)
    x0 = MODEL.from_flat(random_flat_state(rng, scene))
    nominal = rng.uniform(MODEL.input_lower, MODEL.input_upper, (14, 3))

    def run(filt, x, us):
        out = []
        for u in us:
            res = filt.filter(x, u, scene)
            out.append((res.u.tobytes(), res.objective, res.solver_status))
            x = MODEL.step(x, res.u, DT)
        return out, x

    filt = FMPCCBF(MODEL, DT, eta=1e4, eps=10.0)
    _, x = run(filt, x0, nominal[:6])
    clone = pickle.loads(pickle.dumps(filt))
    assert run(filt, x, nominal[6:])[0] == run(clone, x, nominal[6:])[0]
    filt.reset()
    fresh = FMPCCBF(MODEL, DT, eta=1e4, eps=10.0)
    assert run(filt, x0, nominal)[0] == run(fresh, x0, nominal)[0]


def test_the_flat_maps_fast_path_is_the_batch_path_bit_for_bit():
    rng = np.random.default_rng(5)
    z = np.column_stack([rng.normal(size=(50, 6)), rng.uniform(-4, 4, (50, 3))])
    x, j = MODEL.from_flat(z), rng.normal(0, 5, (50, 3))
    for k in range(50):
        assert MODEL.to_flat(x[k]).tobytes() == MODEL.to_flat(x[k : k + 1])[0].tobytes()
        assert MODEL.from_flat(z[k]).tobytes() == MODEL.from_flat(z[k : k + 1])[0].tobytes()
        assert (MODEL.physical_input(z[k], j[k]).tobytes()
                == MODEL.physical_input(z[k : k + 1], j[k : k + 1])[0].tobytes())  # fmt: skip
        u = MODEL.physical_input(z[k], j[k])
        assert MODEL.flat_input(x[k], u).tobytes() == MODEL.flat_input(x[k : k + 1], u)[0].tobytes()
    bad = x[0].copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        MODEL.to_flat(bad)
    with pytest.raises(ValueError, match="finite"):
        MODEL.flat_input(x[0], np.array([np.inf, 0.0, 0.0]))
