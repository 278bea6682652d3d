"""Copies continue bit for bit: a shield (or a shielded env) pickled or deep-copied in the
middle of an episode steps exactly as the original does.

Truth is the original itself: both are stepped with the same inputs for 120 steps and every
state, input and status must have the same bytes. The persistent PIQP solver is the part
that needs care (its answers depend on the data it was set up with:
``fmpc_shield.qp.backends.piqp``); the gatekeeper's memo and the filter's stored plan are copied
with the rest.
"""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
from plants import CAR, CASES, POINT, Case

from fmpc_shield import FMPCShield, Shield
from fmpc_shield.registration import SHIELDED_ENV_ID

COPIES = {"pickle": lambda obj: pickle.loads(pickle.dumps(obj)), "deepcopy": copy.deepcopy}
copies = pytest.mark.parametrize("how", list(COPIES))
SHIELDS = [(CAR, "fmpc_cbf"), (CAR, "ecbf"), (POINT, "fmpc_cbf")]


def nominal_inputs(case: Case, n: int, seed: int = 0) -> np.ndarray:
    """Random nominal inputs over (and beyond) the box, held for a few steps each."""
    rng = np.random.default_rng(seed)
    lo, hi = case.model.input_lower, case.model.input_upper
    held = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (n // 5 + 1, lo.size))
    return np.repeat(held, 5, axis=0)[:n]


def run(shield: Shield, case: Case, x: np.ndarray, inputs: np.ndarray):
    """Step ``shield`` in closed loop; the byte strings of every state, input and status."""
    scene = case.charge[0]
    trace = []
    for u_nom in inputs:
        r = shield.step(x, u_nom, scene)
        trace.append(
            (x.tobytes(), r.u.tobytes(), r.status, r.backup_used, repr(r.filter_result.xi))
        )
        x = r.next_state if r.next_state is not None else case.model.step(x, r.u, case.dt)
    return trace, x


@copies
@pytest.mark.parametrize("case,filter_name", SHIELDS, ids=[f"{c.name}-{f}" for c, f in SHIELDS])
def test_a_copied_shield_continues_bit_for_bit(case, filter_name, how):
    shield = Shield(case.model, case.dt, filter=filter_name)
    inputs = nominal_inputs(case, 150)
    _, x = run(shield, case, case.charge[1], inputs[:30])
    clone = COPIES[how](shield)
    expected, x_end = run(shield, case, x, inputs[30:])
    got, clone_end = run(clone, case, x, inputs[30:])
    assert got == expected
    assert clone_end.tobytes() == x_end.tobytes()


def nan_safe(info: dict) -> dict:
    shield = dict(info["shield"])
    shield["xi"] = repr(shield["xi"])  # nan == nan is False
    return {**info, "shield": shield}


def env_trace(env: gym.Env, actions: np.ndarray):
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs.tobytes(), reward, terminated, truncated, repr(nan_safe(info))))
        if terminated or truncated:
            break
    return out


@copies
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_copied_shielded_env_continues_bit_for_bit(case, how):
    """The registered car env (and the point-mass test plant) inside ``FMPCShield``, copied
    after 30 steps: the next 120 steps give the same observations, rewards and infos."""
    env = gym.make(SHIELDED_ENV_ID) if case is CAR else FMPCShield(case.make_env())
    env.reset(seed=4)
    rng = np.random.default_rng(5)
    actions = rng.uniform(env.action_space.low, env.action_space.high, (150, 2))
    actions = np.repeat(actions[::5], 5, axis=0)
    env_trace(env, actions[:30])
    clone = COPIES[how](env)
    expected = env_trace(env, actions[30:])
    assert len(expected) > 20
    assert env_trace(clone, actions[30:]) == expected
    assert clone.unwrapped.state.tobytes() == env.unwrapped.state.tobytes()
