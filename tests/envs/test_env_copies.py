"""Copies of ``AckermannBarrierEnv`` (``copy.deepcopy``, ``pickle``) taken mid-episode carry the
whole episode (scene, events, appeared barriers, counters, the pending handoff, the trail, the
generator) and continue bit for bit as the original does.

Truth: the original itself, stepped with the same actions after the copy was taken.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from env_truth import CertifiesEverything

from fmpc_shield.envs import AckermannBarrierEnv
from fmpc_shield.interface import InputHandoff

CONFIG = {
    "moving": True,
    "appear": True,
    "n_appear": 3,
    "appear_time": (0.2, 1.5),
    "terminate_on_violation": False,
}
COPIES = {"deepcopy": copy.deepcopy, "pickle": lambda env: pickle.loads(pickle.dumps(env))}


def same_step(a, b):
    """Two step results, equal bit for bit (observations, rewards, flags, infos)."""
    assert a[0].tobytes() == b[0].tobytes()
    assert a[1:4] == b[1:4]
    assert a[4] == b[4]


def play(env, actions):
    return [env.step(a) for a in actions]


@pytest.mark.parametrize("how", sorted(COPIES))
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_an_unshielded_copy_continues_bit_for_bit(how, render_mode):
    env = AckermannBarrierEnv(CONFIG, render_mode=render_mode)
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (120, 2))
    play(env, actions[:40])
    if render_mode is not None:
        env.render()
    twin = COPIES[how](env)
    assert twin.scene is not env.scene  # a copy, not a view
    for a, b in zip(play(env, actions[40:]), play(twin, actions[40:])):
        same_step(a, b)
    np.testing.assert_array_equal(twin.state, env.state)
    assert twin.barriers is not env.barriers and len(twin.barriers) == len(env.barriers)
    for name in ("skipped", "postponed", "not_viable", "uncertified"):
        assert getattr(twin.events, name) == getattr(env.events, name)
    assert twin.np_random.bit_generator.state == env.np_random.bit_generator.state
    a, b = env.reset(), twin.reset()  # the next scene is drawn from the copied generator
    assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
    if render_mode is not None:
        np.testing.assert_array_equal(env.render(), twin.render())
        env.close()
        twin.close()


@pytest.mark.parametrize("how", sorted(COPIES))
def test_a_copy_carries_the_pending_handoff_and_the_attached_certificate(how):
    env = AckermannBarrierEnv(CONFIG)
    env.attach(CertifiesEverything(0.2))
    env.reset(seed=2)
    for k in range(30):
        action = np.array([np.sin(k), np.cos(k)])
        env.hand_over(InputHandoff(env.action_to_input(action), action, env.state, None))
        if k == 15:  # copied between the handoff and the step
            twin = COPIES[how](env)
            same_step(env.step(action), twin.step(action))
            continue
        out = env.step(action)
        if k > 15:
            twin.hand_over(InputHandoff(twin.action_to_input(action), action, twin.state, None))
            same_step(out, twin.step(action))
    with pytest.raises(TypeError, match="without an input certified"):
        twin.step(np.zeros(2))  # the copy is still attached
