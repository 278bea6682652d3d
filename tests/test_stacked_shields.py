"""A shield under a shield is refused: at construction, and at run time.

``FMPCShield(FMPCShield(env, certify=False))`` used to be accepted: the inner, uncertified
shield handed the plant its own input after the outer one, the plant's bit-for-bit check
compared against that last handoff and passed, and the plant applied an input the outer
gatekeeper never certified (random rollouts of the car with an FMPC-CBF shield inside entered
barriers: 3 steps in the first 957, seeds 0-3). Both orders (a certified shield over an
uncertified one and the reverse) and both inner filters are refused; the legitimate ways to
get a second shielded env (a copy, a pickle, ``gym.make`` of a shielded id, a vector env) are
not stacks and keep working.
"""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
from plants import PointMassEnv

from fmpc_shield import FMPCShield, wrappers
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.interface import InputHandoff, InputSlot
from fmpc_shield.registration import SHIELDED_ENV_ID

#: (outer certify, inner certify): a certified shield over a bare filter, and the reverse.
ORDERS = [(True, False), (False, True)]
stacks = pytest.mark.parametrize(
    ("outer_certify", "inner_certify", "inner_filter"),
    [(o, i, f) for o, i in ORDERS for f in ("fmpc_cbf", "ecbf")],
    ids=[f"outer{o:d}-inner{i:d}-{f}" for o, i in ORDERS for f in ("fmpc_cbf", "ecbf")],
)


def _plant() -> gym.Env:
    return gym.wrappers.TimeLimit(AckermannBarrierEnv(), 200)


@stacks
def test_a_shield_over_a_shield_is_refused_at_construction(
    outer_certify, inner_certify, inner_filter
):
    inner = FMPCShield(_plant(), filter=inner_filter, certify=inner_certify)
    with pytest.raises(ShieldBypassError, match="a shield under a shield") as caught:
        FMPCShield(inner, certify=outer_certify)
    message = str(caught.value)
    outer_name = f"FMPCShield(filter='fmpc_cbf', certify={outer_certify})"
    inner_name = f"FMPCShield(filter={inner_filter!r}, certify={inner_certify})"
    assert f"{outer_name} cannot wrap an environment that {inner_name} shields" in message
    assert "FMPCShield -> TimeLimit -> AckermannBarrierEnv" in message  # the stack, named
    assert isinstance(caught.value, TypeError)
    # the inner shield is untouched and steps on, certified as before
    inner.reset(seed=0)
    _, _, _, _, info = inner.step(np.zeros(2, dtype=np.float32))
    assert info["shield"]["certified"]


def test_a_shield_over_a_wrapped_shield_is_refused_naming_the_route():
    inner = FMPCShield(_plant(), certify=False)
    with pytest.raises(ShieldBypassError, match="OrderEnforcing -> FMPCShield -> TimeLimit"):
        FMPCShield(gym.wrappers.OrderEnforcing(inner))


@pytest.mark.parametrize("between", [False, True], ids=["bare", "wrapped"])
@pytest.mark.parametrize("make", [_plant, PointMassEnv], ids=["car", "point"])
def test_a_second_shield_on_a_shielded_plant_is_refused_by_the_plant(make, between):
    """The plant itself of a shielded env (``env.unwrapped``), wrapped by a new shield: the
    chain holds no shield, the plant's input slot does (``InputSlot.attach``)."""
    first = FMPCShield(make(), certify=False)
    plant = first.unwrapped
    env = gym.wrappers.TimeLimit(plant, 10) if between else plant
    with pytest.raises(ShieldBypassError, match="already has a shield on top"):
        FMPCShield(env)


def test_the_input_slot_refuses_a_second_attach_and_a_second_handoff():
    slot = InputSlot()
    slot.attach("the first shield")
    with pytest.raises(ShieldBypassError, match=r"on top \(the first shield\), so the second"):
        slot.attach("the second")
    x, action = np.zeros(4), np.array([0.5, -0.25])
    first = InputHandoff(action, action, x, None, route=("FMPCShield", "TimeLimit"))
    slot.put(first)
    with pytest.raises(ShieldBypassError, match="second certified input before it took the first"):
        slot.put(InputHandoff(action, action, x, None, route=("TimeLimit",)))
    assert slot.take(action, x) is first  # the refused one replaced nothing
    slot.put(first)  # taken: the next one is welcome
    slot.clear()
    slot.put(first)  # cleared (reset): welcome too


class PermissivePlant(AckermannBarrierEnv):
    """A plant whose ``attach`` lets any number of shields attach (a third-party env that
    forwards its handoffs to an ``InputSlot`` but keeps its own ``attach``)."""

    def attach(self, certificate) -> None:
        self._certificate = certificate
        self._slot._attached = True


@stacks
def test_a_stack_that_got_past_construction_is_refused_at_its_first_step(
    monkeypatch, outer_certify, inner_certify, inner_filter
):
    """The run-time check: a second handoff before the plant took the first."""
    monkeypatch.setattr(wrappers, "_refuse_a_shield_below", lambda *_: None, raising=False)
    inner = FMPCShield(
        gym.wrappers.TimeLimit(PermissivePlant(), 200), filter=inner_filter, certify=inner_certify
    )
    outer = FMPCShield(inner, certify=outer_certify)  # built: both checks at construction off
    outer.reset(seed=0)
    with pytest.raises(ShieldBypassError, match="two shields are stacked") as caught:
        outer.step(np.zeros(2, dtype=np.float32))
    assert "the first came down FMPCShield -> TimeLimit, the second down TimeLimit" in str(
        caught.value
    )


def test_copies_pickles_make_and_vector_envs_are_not_stacks():
    env = gym.make(SHIELDED_ENV_ID)
    again = gym.make(env.spec)  # a second env of the same id: its own plant
    env.reset(seed=1)
    again.reset(seed=1)
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    action = np.array([0.3, -0.2], dtype=np.float32)
    expected = env.step(action)[0]
    for twin in [again, *twins]:
        np.testing.assert_array_equal(twin.step(action)[0], expected)
    vec = gym.make_vec(SHIELDED_ENV_ID, num_envs=2, vectorization_mode="sync")
    vec.reset(seed=0)
    vec.step(np.zeros((2, 2), dtype=np.float32))
    vec.close()
