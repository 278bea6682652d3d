"""The shield (``Shield``), over both models.

The shield is checked over the Ackermann car and the point mass (``tests/plants``): safety
along closed loops (the barriers' own ``h`` after each of the plant's own steps), the
validation of ``Shield.step`` at its entry, its construction rules, and a filter handed in
as an instance. The wrapper: ``test_fmpc_shield.py``; the registered ids:
``test_registration.py``.
"""

import pickle

import numpy as np
import pytest
from plants import CAR, CASES, POINT, PassThrough, PointMassEnv

from fmpc_shield import FMPCShield
from fmpc_shield.barriers import Circle, MovingBarrier
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.filters.fmpc import FMPCCBF
from fmpc_shield.shield import Shield

cases = pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])


# ----------------------------------------------------------------------------- Shield


@cases
def test_shield_closed_loop_is_safe_and_reports_the_next_state(case):
    """A nominal input charging at an obstacle: no barrier touched, every input in the box,
    every state certified; ``next_state`` is the model's step under the applied input when
    the filter's input was applied, and when a committed trajectory flew (None when the
    one-step gate's backup flew)."""
    scene, x, nominal = case.charge
    shield = Shield(case.model, case.dt)
    backups = 0
    for _ in range(150):
        r = shield.step(x, nominal, scene)
        assert case.in_box(r.u) and r.certified
        assert r.correction == pytest.approx(float(np.linalg.norm(r.u - r.u_nominal)))
        np.testing.assert_array_equal(r.u_nominal, case.model.clip_input(nominal))
        nxt = case.model.step(x, r.u, case.dt)
        backups += r.backup_used
        if r.next_state is None:
            assert r.backup_used and r.gate.trajectory is None
        else:
            np.testing.assert_array_equal(r.next_state, nxt)
        x = nxt
        z = case.model.to_flat(x)
        assert all(float(b.h(z)) >= 0.0 for b in scene)
    assert shield.margin == 0.2 and shield.backup.margin == 0.2


@cases
def test_shield_step_validates_once_at_the_entry(case):
    scene, x, nominal = case.charge
    shield = Shield(case.model, case.dt)
    with pytest.raises(TypeError, match="u_nominal"):
        shield.step(x, nominal + 0j, scene)
    with pytest.raises(TypeError, match="u_nominal"):
        shield.step(x, ["fast", "left"], scene)
    with pytest.raises(ValueError, match="u_nominal"):
        shield.step(x, nominal[None], scene)
    with pytest.raises(ValueError, match="x"):
        shield.step(np.append(x, 0.0), nominal, scene)
    with pytest.raises(TypeError, match="x"):
        shield.step(x.astype(complex), nominal, scene)
    with pytest.raises(TypeError, match="u_nominal must be an array of real numbers"):
        shield.step(x, np.array([True, False]), scene)
    with pytest.raises(TypeError, match="sequence of Barrier"):
        shield.step(x, nominal, scene[1])
    with pytest.raises(TypeError, match="certification_barriers"):
        shield.step(x, nominal, scene, certification_barriers=[scene[0], "wall"])
    moving = MovingBarrier(Circle((5.0, 5.0), 1.0), (9.0, 5.0), 3.0)
    with pytest.raises(TypeError, match="envelope"):
        shield.step(x, nominal, [scene[0], moving])


@cases
def test_shield_construction_rules(case):
    model, dt = case.model, case.dt
    for key in ("dt", "backup"):
        with pytest.raises(ValueError, match=f"must not contain '{key}': the shield passes"):
            Shield(model, dt, filter_options={key: 0.1})
    with pytest.raises(ValueError, match="differs from the given backup's margin"):
        Shield(model, dt, backup=case.backup(margin=0.3), margin=0.2)
    shield = Shield(model, dt, backup=case.backup(margin=0.3))
    assert shield.margin == 0.3 and shield.gatekeeper.backup is shield.backup
    with pytest.raises(TypeError, match="BackupPolicy"):
        Shield(model, dt, backup=object())
    with pytest.raises(TypeError, match="SafetyFilter"):
        Shield(model, dt, filter=object())
    other = CAR.model if case is POINT else POINT.model
    with pytest.raises(ValueError, match="not the shield's model"):
        Shield(model, dt, filter=PassThrough(other))
    with pytest.raises(ValueError, match="filter_options configure a named filter"):
        Shield(model, dt, filter=PassThrough(model), filter_options={"horizon": 3})
    with pytest.raises(ValueError, match="filter instance has its own objective"):
        Shield(model, dt, filter=PassThrough(model), weights="minimal")
    with pytest.raises(TypeError, match="FlatSystem"):
        Shield("car", dt)
    pickle.loads(pickle.dumps(Shield(model, dt)))


@pytest.mark.parametrize(
    "filter_name,valid",
    [("fmpc_cbf", ["horizon", "beta", "solver", "prune"]), ("ecbf", ["k0", "k1", "solver"])],
)
def test_a_misspelt_filter_option_lists_the_valid_keys(filter_name, valid):
    """A key the named filter does not take is named, with the filter's valid keys (never a
    private class's 'unexpected keyword argument')."""
    with pytest.raises(ValueError, match=f"unknown key.*'horizn'.*{filter_name}") as info:
        Shield(CAR.model, CAR.dt, filter=filter_name, filter_options={"horizn": 10})
    message = str(info.value)
    assert all(f"'{key}'" in message for key in valid)
    assert "'dt'" not in message and "'backup'" not in message and "'model'" not in message
    with pytest.raises(TypeError, match="filter_options must be a mapping"):
        Shield(CAR.model, CAR.dt, filter=filter_name, filter_options=[("horizon", 10)])
    with pytest.raises(ValueError, match="unknown key"):
        FMPCShield(AckermannBarrierEnv(), filter=filter_name, filter_options={"horizn": 10})


def test_ecbf_exists_only_for_the_car():
    Shield(CAR.model, CAR.dt, filter="ecbf")
    with pytest.raises(ValueError, match="ecbf' exists only for the Ackermann car"):
        Shield(POINT.model, POINT.dt, filter="ecbf")
    with pytest.raises(ValueError, match="ecbf' exists only for the Ackermann car"):
        FMPCShield(PointMassEnv(), filter="ecbf")


@cases
def test_a_filter_instance_is_used_as_given(case):
    """``filter=FMPCCBF(...)`` with the paper's weights gives exactly the named filter's steps."""
    scene, x, nominal = case.charge
    backup = case.backup()
    named = Shield(case.model, case.dt, backup=backup, weights="paper")
    given = Shield(case.model, case.dt, filter=FMPCCBF(case.model, dt=case.dt, backup=backup))
    assert given.filter_name == "FMPCCBF"
    for _ in range(20):
        a, b = named.step(x, nominal, scene), given.step(x, nominal, scene)
        assert a.u.tobytes() == b.u.tobytes() and a.status == b.status
        x = case.model.step(x, a.u, case.dt)
