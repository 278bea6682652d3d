"""One keyword vocabulary: every key of a bare id's ``default_config()`` is a keyword of every
id of its platform (the shielded ones take the shield's too), except that the constrained ids
refuse other values of the keys the view fixes, with the rule.

Truth: the spec itself, each id's entry point as ``gymnasium.make`` calls it, with every key
at its default value; the made env's ``config`` must hold it.
"""

from __future__ import annotations

import gymnasium as gym
import pytest

import fmpc_shield  # noqa: F401 (registers the ids)
from fmpc_shield.envs.cmdp import CONSTRAINED_CONFIG
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.registration import (
    ENV_ID,
    ENV_IDS,
    QUADROTOR_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
    SHIELDED_ENV_ID,
)
from fmpc_shield.shield import SHIELD_OPTIONS
from fmpc_shield.wrappers import FMPCShield

SHIELDED = [i for i in ENV_IDS if i.endswith("Shielded-v0")]
CONSTRAINED = [i for i in ENV_IDS if "Constrained" in i]
RULE = "the constrained view fixes terminate_on_violation=False, violation_penalty=0.0"


def _defaults(env_id: str) -> dict:
    """The bare env's keys with their defaults (the id's plant's class)."""
    return type(gym.make(env_id).unwrapped).default_config()


def _shield(env: gym.Env) -> FMPCShield:
    while not isinstance(env, FMPCShield):
        env = env.env
    return env


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_env_key_is_a_keyword_of_every_id(env_id):
    for key, value in _defaults(env_id).items():
        if env_id in CONSTRAINED and key in CONSTRAINED_CONFIG:
            with pytest.raises(InvalidArgumentError, match=f"keyword {key}=.*{RULE}"):
                gym.make(env_id, **{key: value})
            fixed = CONSTRAINED_CONFIG[key]  # the view's own value is accepted
            assert gym.make(env_id, **{key: fixed}).unwrapped.config[key] == fixed
            continue
        env = gym.make(env_id, **{key: value})
        assert env.unwrapped.config[key] == value, (env_id, key)
        assert env.spec.kwargs[key] == value  # the spec records it: a round trip remakes it
    env = gym.make(env_id, moving=True, n_rays=8)
    env.reset(seed=0)
    again = gym.make(env.spec)
    assert again.unwrapped.config["moving"] and again.unwrapped.config["n_rays"] == 8


@pytest.mark.parametrize("env_id", SHIELDED)
def test_a_shielded_id_sends_each_keyword_where_it_belongs(env_id):
    for key, value in {**SHIELD_OPTIONS, "correction_penalty": 0.5}.items():
        shield = _shield(gym.make(env_id, **{key: value}))
        assert shield._saved_kwargs[key] is value, key  # the shield's own, as given
    env = gym.make(env_id, margin=0.3, moving=True, certify=False, correction_penalty=0.5)
    shield = _shield(env)
    assert shield.shield.margin == 0.3 and env.unwrapped.config["margin"] == 0.3  # both
    assert env.unwrapped.config["moving"] and shield.shield.gatekeeper is None
    assert shield.correction_penalty == 0.5
    none = gym.make(env_id, margin=None)  # the shield's default: the plant keeps its own
    assert none.unwrapped.config["margin"] == _defaults(env_id)["margin"]


@pytest.mark.parametrize("env_id", SHIELDED)
def test_an_unknown_keyword_lists_both_vocabularies(env_id):
    with pytest.raises(ArgumentTypeError, match=r"\['movng'\]") as caught:
        gym.make(env_id, movng=True)
    message = str(caught.value)
    assert "the shield's: filter, backup, certify, margin, weights" in message
    assert "correction_penalty" in message
    assert "the environment's" in message and "moving" in message and "n_rays" in message


@pytest.mark.parametrize("env_id", CONSTRAINED)
def test_a_constrained_id_refuses_the_fixed_keys_in_config_too(env_id):
    for key, fixed in CONSTRAINED_CONFIG.items():
        other = (not fixed) if isinstance(fixed, bool) else 50.0
        with pytest.raises(InvalidArgumentError, match=f"{env_id}: config {key}=.*{RULE}"):
            gym.make(env_id, config={key: other})
    config = gym.make(env_id, config={"n_rays": 8}).unwrapped.config
    assert config["n_rays"] == 8 and all(config[k] == v for k, v in CONSTRAINED_CONFIG.items())


def test_the_bare_and_shielded_ids_of_a_platform_agree():
    for bare, shielded in ((ENV_ID, SHIELDED_ENV_ID),
                           (QUADROTOR_ENV_ID, QUADROTOR_SHIELDED_ENV_ID)):  # fmt: skip
        a = gym.make(bare, moving=True, dt=0.04).unwrapped.config
        b = gym.make(shielded, moving=True, dt=0.04).unwrapped.config
        assert a == b


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_an_unknown_keyword_is_refused_in_pythons_wording(env_id):
    # TorchRL's GymEnv passes frameskip=1 and drops it only on Python's own message for it
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gym.make(env_id, frameskip=1)
