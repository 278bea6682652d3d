"""The shield's Gymnasium wrapper (``FMPCShield``), over both models.

The wrapper is checked over the Ackermann car (``AckermannBarrierEnv``) and the point mass
(``tests/plants.PointMassEnv``, action bounds ``[-2, 2]``): Gymnasium contracts, safety along
closed loops (the barriers' own ``h``), the validation of the agent's action, the plant
handoff, wrappers in between, the reward's correction penalty, pickling, and the shield's
keyword arguments (declared once by ``Shield``, forwarded by the wrapper and the shielded ids).
"""

import inspect
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from plants import CAR, CASES, POINT, PassThrough, PointMassEnv

from fmpc_shield import ArgumentTypeError, FMPCShield, Shield
from fmpc_shield.envs.car.env import AckermannBarrierEnv
from fmpc_shield.errors import ShieldBypassError
from fmpc_shield.registration import (
    CONSTRAINED_SHIELDED_ENV_ID,
    QUADROTOR_SHIELDED_ENV_ID,
    SHIELDED_ENV_ID,
)
from fmpc_shield.shield import SHIELD_OPTIONS

cases = pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])

SHIELD_KEYS = {
    "intervened",
    "correction",
    "xi",
    "status",
    "infeasible",
    "solver_fault",
    "backup_used",
    "certified",
}


# ----------------------------------------------------------------------------- helpers
def _rollout(env, seed, steps=60):
    """Random actions inside the action space's bounds."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(low, high))
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def _bounds(env) -> tuple[np.ndarray, np.ndarray]:
    space = env.unwrapped.action_space
    return space.low.astype(float), space.high.astype(float)


class Repeat(gym.ActionWrapper):
    """Sticky actions: every step after reset gets the episode's first action."""

    def reset(self, **kwargs):
        self._first = None
        return super().reset(**kwargs)

    def action(self, action):
        if self._first is None:
            self._first = np.array(action)
        return self._first


class AttachCounting(PointMassEnv):
    attached = 0

    def attach(self, certificate) -> None:
        self.attached += 1
        super().attach(certificate)


# ----------------------------------------------------------------------------- FMPCShield


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
@cases
def test_gymnasium_checker_passes_for_both_models(case):
    check_env(FMPCShield(case.make_env()), skip_render_check=True)


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
def test_gymnasium_checker_passes_for_the_test_plant():
    check_env(PointMassEnv(), skip_render_check=True)


@cases
def test_same_seed_same_episode(case):
    a = _rollout(FMPCShield(case.make_env()), seed=3)
    b = _rollout(FMPCShield(case.make_env()), seed=3)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a[0][0], b[0][0])
    for (oa, ra, ta, tra, ia), (ob, rb, tb, trb, ib) in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert (ra, ta, tra) == (rb, tb, trb)
        assert ia == ib


@cases
def test_reset_makes_episodes_repeatable_on_one_instance(case):
    env = FMPCShield(case.make_env())
    a = _rollout(env, seed=11)
    b = _rollout(env, seed=11)
    for (oa, ra, *_, ia), (ob, rb, *_, ib) in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb
        assert ia == ib


@cases
def test_reset_info_has_neutral_shield_values(case):
    env = FMPCShield(case.make_env())
    _, info = env.reset(seed=1)
    shield = info["shield"]
    assert set(shield) == SHIELD_KEYS
    assert shield["status"] == "reset" and np.isnan(shield["xi"])
    assert (shield["intervened"], shield["correction"]) == (False, 0.0)
    assert (shield["infeasible"], shield["backup_used"], shield["solver_fault"]) == (False,) * 3
    plant = env.unwrapped
    truth = bool(env.shield.backup.certify(plant.state, plant.certification_barriers).any())
    assert shield["certified"] is truth is True  # both plants start certified
    _, info = FMPCShield(case.make_env(), certify=False).reset(seed=1)
    assert info["shield"]["certified"] is True


STEP_CASES = [(CAR, "fmpc_cbf", True), (CAR, "fmpc_cbf", False), (CAR, "ecbf", True)]
STEP_CASES += [(POINT, "fmpc_cbf", True), (POINT, "fmpc_cbf", False)]


@pytest.mark.parametrize(
    "case,filter_name,certify", STEP_CASES, ids=[f"{c.name}-{f}-{k}" for c, f, k in STEP_CASES]
)
def test_shield_input_stays_in_the_box(case, filter_name, certify):
    env = FMPCShield(case.make_env(), filter=filter_name, certify=certify)
    high = _bounds(env)[1]
    rng = np.random.default_rng(0)
    env.reset(seed=5)
    for _ in range(60):
        # saturated and far-out-of-range agent actions
        action = rng.choice([-3.0, -1.0, 1.0, 3.0], size=2) * high
        obs, _, terminated, truncated, info = env.step(action)
        assert case.in_box(env.last_result.u)
        assert set(info["shield"]) == SHIELD_KEYS
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            env.reset()


@cases
def test_action_bounds_come_from_the_action_space(case):
    """With a pass-through filter and no gate, the applied action is the agent's clipped into
    the space's own bounds (for the point mass ``[-2, 2]``, not ``[-1, 1]``)."""
    env = FMPCShield(case.make_env(), filter=PassThrough(case.model), certify=False)
    low, high = _bounds(env)
    env.reset(seed=0)
    action = np.array([0.75, 1.5]) * high  # inside on axis 0, beyond the bound on axis 1
    _, _, _, _, info = env.step(action)
    applied = env.unwrapped.input_to_action(env.last_result.u)
    np.testing.assert_allclose(applied, np.clip(action, low, high), rtol=0, atol=1e-12)
    assert not info["shield"]["intervened"] and info["shield"]["correction"] < 1e-12
    assert env.action_space is env.unwrapped.action_space


@cases
def test_bad_actions_are_blamed_on_action(case):
    env = FMPCShield(case.make_env())
    env.reset(seed=0)
    good = np.zeros(2)
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(good[None])
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.zeros(3))
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        env.step("forward")
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        env.step(["0.5", "0.5"])
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        env.step(good + 1j)
    with pytest.raises(TypeError, match="action must be an array of real numbers"):
        env.step(np.array([True, False]))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([np.nan, 0.0]))
    env.step(good)  # the rejected actions left the episode intact


@pytest.mark.parametrize("wrap", ["rescale", "sticky"])
@cases
def test_a_wrapper_that_changes_actions_is_named(case, wrap):
    """An action wrapper between the shield and the plant makes the plant receive an action
    nobody certified: ``ShieldBypassError`` (a ``TypeError``) naming the wrappers in between."""
    plant = case.make_env()
    low, high = _bounds(plant)
    if wrap == "rescale":
        half = (0.5 * low).astype(np.float32), (0.5 * high).astype(np.float32)
        inner = gym.wrappers.RescaleAction(plant, *half)
        name = "RescaleAction"
    else:
        inner = Repeat(plant)
        name = "Repeat"
    env = FMPCShield(gym.wrappers.TimeLimit(inner, 100))
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    with pytest.raises(ShieldBypassError, match=f"TimeLimit -> {name}"):
        for _ in range(20):
            env.step(rng.uniform(low, high))


@cases
def test_observation_wrappers_underneath_keep_working(case):
    plant = case.make_env()
    seen = []

    def halve(obs):
        seen.append(obs)
        return 0.5 * obs

    halved = gym.wrappers.TransformObservation(plant, halve, plant.observation_space)
    env = FMPCShield(gym.wrappers.TimeLimit(halved, 15))
    obs, _ = env.reset(seed=0)
    for _ in range(15):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs, 0.5 * seen[-1])
        assert "shield" in info
        if terminated or truncated:
            break
    assert truncated or terminated


def test_the_shield_attaches_to_the_plant_once():
    plant = AttachCounting()
    env = FMPCShield(plant)
    for seed in range(2):
        env.reset(seed=seed)
        env.step(np.zeros(2))
    assert plant.attached == 1 and plant._certificate is env.shield.backup


def test_shield_changes_a_colliding_action_and_stays_safe():
    """The car: full speed, no steering, from the paper start at the paper's wall."""
    bare = AckermannBarrierEnv(config={"scenario": "paper"})
    bare.reset(seed=0)
    action = bare.input_to_action(np.array([12.0, 0.0]))
    costs = []
    for _ in range(200):
        _, _, terminated, truncated, info = bare.step(action)
        costs.append(info["cost"])
        if terminated or truncated:
            break
    assert max(costs) == 1.0, "the nominal action must collide for this test to mean anything"

    env = FMPCShield(AckermannBarrierEnv(config={"scenario": "paper"}))
    env.reset(seed=0)
    intervened = 0
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(action)
        assert info["cost"] == 0.0
        assert info["min_barrier"] >= 0.0
        intervened += info["shield"]["intervened"]
        if terminated or truncated:
            break
    assert intervened > 0


def test_the_point_mass_is_kept_off_the_wall():
    """The point mass: full acceleration along +x, which hits a barrier unshielded."""
    bare = PointMassEnv()
    bare.reset(seed=0)
    action = np.array([2.0, 0.0])
    for _ in range(200):
        _, _, terminated, _, info = bare.step(action)
        if terminated:
            break
    assert info["cost"] == 1.0, "the nominal action must collide for this test to mean anything"
    env = FMPCShield(PointMassEnv(), weights="minimal")
    env.reset(seed=0)
    intervened = 0
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(action)
        assert info["cost"] == 0.0 and info["min_barrier"] >= 0.0
        intervened += info["shield"]["intervened"]
        if terminated or truncated:
            break
    assert intervened > 0


@cases
def test_correction_penalty_lowers_the_reward(case):
    plain = FMPCShield(case.make_env())
    taxed = FMPCShield(case.make_env(), correction_penalty=2.0)
    plain.reset(seed=0)
    taxed.reset(seed=0)
    action = plain.unwrapped.input_to_action(case.model.clip_input(case.charge[2]))
    for _ in range(30):
        _, r_plain, *_, info = plain.step(action)
        _, r_taxed, *_ = taxed.step(action)
        assert r_taxed == pytest.approx(r_plain - 2.0 * info["shield"]["correction"])


@cases
def test_pickle_round_trip(case):
    env = FMPCShield(case.make_env())
    env.reset(seed=2)
    for _ in range(5):
        env.step(0.5 * env.action_space.high)
    clone = pickle.loads(pickle.dumps(env))
    assert isinstance(clone, FMPCShield)
    a = _rollout(env, seed=9, steps=20)
    b = _rollout(clone, seed=9, steps=20)
    for (oa, *_), (ob, *_) in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="filter must be one of"):
        FMPCShield(AckermannBarrierEnv(), filter="magic")
    with pytest.raises(ValueError, match="correction_penalty must be >= 0"):
        FMPCShield(AckermannBarrierEnv(), correction_penalty=-1.0)
    with pytest.raises(ValueError, match="margin must be >= 0"):
        FMPCShield(AckermannBarrierEnv(), margin=-0.1)
    with pytest.raises(TypeError, match="ShieldableEnv"):
        FMPCShield(gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="weights must be None or one of"):
        FMPCShield(AckermannBarrierEnv(), weights="gentle")
    with pytest.raises(ValueError, match="ecbf filter has its own objective"):
        FMPCShield(AckermannBarrierEnv(), filter="ecbf", weights="paper")
    assert FMPCShield(AckermannBarrierEnv(), filter="ecbf").shield.weights is None


# ------------------------------------------------------------------- the shield's keywords


def _shield_of(env) -> FMPCShield:
    while not isinstance(env, FMPCShield):
        env = env.env
    return env


def test_the_keywords_are_declared_once_by_shield():
    """``FMPCShield`` and both shielded entry points show ``Shield``'s options (after
    ``model`` and ``dt``), with its defaults, and ``correction_penalty``."""
    from fmpc_shield.envs.car.ids import make_shielded_env
    from fmpc_shield.envs.quadrotor.ids import make_shielded_quadrotor_env

    params = inspect.signature(Shield).parameters
    options = list(params)[2:]
    assert list(SHIELD_OPTIONS) == options
    assert all(SHIELD_OPTIONS[k] == params[k].default for k in options)
    wrapper = inspect.signature(FMPCShield).parameters
    assert list(wrapper) == ["env", *options, "correction_penalty"]
    assert all(wrapper[k].default == params[k].default for k in options)
    assert all(f"``{k}``" in FMPCShield.__doc__ for k in options)  # its docs name them all
    from fmpc_shield.envs.quadrotor.env import QuadrotorBarrierEnv

    for entry, plant in ((make_shielded_env, AckermannBarrierEnv),
                         (make_shielded_quadrotor_env, QuadrotorBarrierEnv)):  # fmt: skip
        env_keys = [k for k in plant.default_config() if k not in options]  # then the env's
        assert list(inspect.signature(entry).parameters) == [
            "config", "render_mode", *options, "correction_penalty", *env_keys
        ]  # fmt: skip


def test_every_keyword_reaches_the_shield_through_every_door():
    backup = CAR.backup(margin=0.3)
    given = {
        "filter": "fmpc_cbf",
        "certify": True,
        "correction_penalty": 0.5,
        "weights": "paper",
        "filter_options": {"horizon": 20},
    }
    doors = {
        "wrapper": lambda **kw: FMPCShield(AckermannBarrierEnv(), **kw),
        "id": lambda **kw: _shield_of(gym.make(SHIELDED_ENV_ID, **kw)),
        "constrained id": lambda **kw: _shield_of(gym.make(CONSTRAINED_SHIELDED_ENV_ID, **kw)),
    }
    for door, make in doors.items():
        for extra in ({"margin": 0.3}, {"backup": backup}):
            env = make(**given, **extra)
            assert env.shield.margin == 0.3 and env.shield.weights == "paper", door
            assert env.shield.filter.params.horizon == 20 and env.correction_penalty == 0.5
            assert set(env._saved_kwargs) == {*SHIELD_OPTIONS, "correction_penalty"}
        assert _shield_of(make()).shield.filter_name == "fmpc_cbf"
    quad = _shield_of(gym.make(QUADROTOR_SHIELDED_ENV_ID, margin=0.25, certify=False))
    assert quad.shield.margin == 0.25 and quad.shield.gatekeeper is None


def test_an_unknown_keyword_is_named_with_the_allowed_ones():
    allowed = ", ".join(SHIELD_OPTIONS)
    with pytest.raises(ArgumentTypeError) as info:
        FMPCShield(AckermannBarrierEnv(), filtr="ecbf")
    assert str(info.value) == (
        "FMPCShield got unknown keyword argument(s) ['filtr']; allowed: correction_penalty, "
        + allowed
    )
    assert isinstance(info.value, TypeError)
    with pytest.raises(TypeError, match=r"\['dt'\] \(dt: the environment's own, not an option\)"):
        FMPCShield(AckermannBarrierEnv(), dt=0.1)
    with pytest.raises(TypeError, match="takes 2 positional arguments"):
        FMPCShield(AckermannBarrierEnv(), "ecbf")  # the options are keywords only
    for env_id, name in [
        (SHIELDED_ENV_ID, "make_shielded_env"),
        (QUADROTOR_SHIELDED_ENV_ID, "make_shielded_quadrotor_env"),
    ]:
        # Python's own words (TorchRL's GymEnv reads them to drop its frameskip keyword)
        unexpected = rf"{name}\(\) got an unexpected keyword argument 'confg'.*allowed: config, "
        with pytest.raises(TypeError, match=unexpected):
            gym.make(env_id, confg={"moving": 1})
