"""``FilterResult.v``: given as a value, or computed on its first read.

The FMPC filters hand ``FilterResult`` a deferred ``psi(x, u)``: a filter or shield step maps
the nominal input once (``vbar = psi(x, u_nominal)``) and no second time only for the record;
the first read of ``v`` computes it, bit for bit what it would have been, and keeps it.
"""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from fmpc_shield import FilterResult, FilterStatus, Shield
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.models.ackermann import Ackermann

SCENE = [KeepInEllipse((40, 0), (60, 45)), Circle((20, 1), 5.0)]
X = np.array([0.0, 0.0, 0.0, 6.0])


def _counting_psi(monkeypatch):
    calls = []
    psi = Ackermann.flat_input

    def counting(self, x, u):
        calls.append(1)
        return psi(self, x, u)

    monkeypatch.setattr(Ackermann, "flat_input", counting)
    return calls


@pytest.mark.parametrize("filter_name", ["fmpc_cbf", "ecbf"])
def test_v_is_psi_of_the_applied_input(filter_name):
    model = Ackermann()
    shield = Shield(model, 0.05, filter=filter_name)
    x = X
    for _ in range(30):
        r = shield.step(x, np.array([12.0, 0.0]), SCENE)
        fr = r.filter_result
        assert fr.v.tobytes() == model.flat_input(x, fr.u).tobytes()
        x = model.step(x, r.u, 0.05)


def test_a_shield_step_maps_the_nominal_only(monkeypatch):
    """One psi per FMPC-CBF step (the nominal's); reading ``v`` adds one, and only once."""
    shield = Shield(Ackermann(), 0.05)
    calls = _counting_psi(monkeypatch)
    r = shield.step(X, np.array([12.0, 0.0]), SCENE)
    assert len(calls) == 1
    v = r.filter_result.v
    assert len(calls) == 2
    assert r.filter_result.v is v and len(calls) == 2


def test_the_deferred_v_copies_pickles_and_stays_frozen():
    model = Ackermann()
    r = Shield(model, 0.05).step(X, np.array([12.0, 0.0]), SCENE).filter_result
    for other in (pickle.loads(pickle.dumps(r)), copy.deepcopy(r), dataclasses.replace(r)):
        assert other.v.tobytes() == model.flat_input(X, r.u).tobytes()
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.v = np.zeros(2)
    assert [f.name for f in dataclasses.fields(FilterResult)][:3] == ["u", "v", "u_nominal"]


def test_a_given_v_is_kept_as_given():
    v = np.array([1.0, 2.0])
    r = FilterResult(np.zeros(2), v, np.zeros(2), FilterStatus.OPTIMAL, "solved")
    assert r.v is v
    assert "v=array([1., 2.])" in repr(r)
