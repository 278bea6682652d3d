"""Policy evaluation on fixed episode seeds, and the environment factory training shares.

``evaluate`` runs a policy for ``episodes`` episodes, episode ``k`` reset with seed
``seed + k``, so two policies (or one policy at two points of its training) evaluated with the
same ``seed`` face exactly the same barrier layouts. It keeps, per episode, the return (the
environment's reward, summed), the smallest barrier value and the episode's
``SafetyCounters`` (steps, success, violating steps, and when shielded the shield's
interventions, backups and unsolved filter QPs); ``EvalResult.summary()`` gives their rates
(a violation rate counts *episodes* with any violating step).

``make_env`` is the picklable factory that training (``make_vec_env``, also in subprocess
workers) and evaluation both build environments with: it registers the package's ids, makes
the registered id (with its registered episode limit), adds
``fmpc_shield.envs.cmdp.EpisodeCostStatistics`` (``info["episode_cost"]`` at each episode's
end, which SB3's ``Monitor`` logs), optionally ``CorrectionObservation``, and outermost
``ActionRepeat`` when the agent acts every few env steps.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import RecordConstructorArgs
from numpy.typing import NDArray

from fmpc_shield._validate import positive_int
from fmpc_shield.agents.action_repeat import ActionRepeat
from fmpc_shield.agents.counters import COUNTER_FIELDS, SafetyCounters
from fmpc_shield.agents.rollouts import Episode, play_episode
from fmpc_shield.envs.cmdp import EpisodeCostStatistics
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.registration import register_envs

if TYPE_CHECKING:
    from fmpc_shield.wrappers import FMPCShield

__all__ = [
    "CorrectionObservation",
    "EvalResult",
    "Policy",
    "RandomPolicy",
    "evaluate",
    "make_env",
]


class Policy(Protocol):
    """What ``evaluate`` needs of a policy: SB3's ``predict`` signature."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[Any, Any]: ...


def _find_shield(env: gym.Env) -> FMPCShield | None:
    """The ``FMPCShield`` in ``env``'s wrapper chain, or None."""
    from fmpc_shield.wrappers import FMPCShield  # the shield stack loads only when needed

    current: gym.Env = env
    while True:
        if isinstance(current, FMPCShield):
            return current
        if not isinstance(current, gym.Wrapper):
            return None
        current = current.env


class CorrectionObservation(gym.ObservationWrapper, RecordConstructorArgs):
    """Append the shield's last action correction to the observation.

    The agent sees ``[obs, a_applied - a_agent]`` where ``a_agent`` is its previous action
    clipped into ``[-1, 1]`` and ``a_applied`` the action the shield sent to the plant (both
    in action units); zeros after ``reset``. The norm of the appended part is
    ``info["shield"]["correction"]`` (up to the float32 cast of the applied action). Knowing
    how it was corrected lets the agent learn where the shield acts instead of treating the
    correction as unexplained environment noise.

    Needs an ``FMPCShield`` inside ``env`` and a 1-D ``Box`` observation and action space.
    """

    def __init__(self, env: gym.Env) -> None:
        RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        shield = _find_shield(env)
        if shield is None:
            raise ArgumentTypeError(
                "CorrectionObservation needs an FMPCShield inside env; found none"
            )
        obs_space, act_space = env.observation_space, env.action_space
        if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
            raise ArgumentTypeError(
                f"CorrectionObservation needs a 1-D Box observation space, got {obs_space}"
            )
        if not (isinstance(act_space, spaces.Box) and len(act_space.shape) == 1):
            raise ArgumentTypeError(
                f"CorrectionObservation needs a 1-D Box action space, got {act_space}"
            )
        self._shield = shield
        self._n_act = int(act_space.shape[0])
        # a_applied and a_agent both lie in [-1, 1], so each component of the difference in [-2, 2].
        dtype = obs_space.dtype
        bound = np.full(self._n_act, 2.0, dtype=dtype)
        self.observation_space = spaces.Box(
            low=np.concatenate([obs_space.low, -bound]).astype(dtype),
            high=np.concatenate([obs_space.high, bound]).astype(dtype),
            dtype=dtype,
        )
        self._correction = np.zeros(self._n_act, dtype=dtype)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._correction = np.zeros(self._n_act, dtype=self.observation_space.dtype)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        agent_action = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.env.step(action)
        result = self._shield.last_result
        if result is None:  # pragma: no cover - FMPCShield sets it on every step
            raise RuntimeError("FMPCShield.last_result is None after a step")
        applied = np.asarray(self._shield.plant.input_to_action(result.u), dtype=np.float32)
        self._correction = (applied - agent_action).astype(self.observation_space.dtype)
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation: NDArray[Any]) -> NDArray[Any]:
        obs = np.asarray(observation, dtype=self.observation_space.dtype)
        return np.concatenate([obs, self._correction])


def make_env(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    observe_correction: bool = False,
    action_repeat: int = 1,
) -> gym.Env:
    """``gymnasium.make(env_id, **env_kwargs)`` inside ``EpisodeCostStatistics``, with
    ``CorrectionObservation`` if asked, inside ``ActionRepeat(action_repeat)`` when that is
    above 1.

    Registers the package's ids first (idempotent), so it works in a fresh subprocess worker;
    module-level, so ``SubprocVecEnv`` can pickle it.
    """
    if not isinstance(env_id, str) or not env_id:
        raise ArgumentTypeError(f"env_id must be a non-empty string, got {env_id!r}")
    if env_kwargs is not None and not isinstance(env_kwargs, Mapping):
        raise ArgumentTypeError(
            f"env_kwargs must be a mapping or None, got {type(env_kwargs).__name__}"
        )
    register_envs()
    env: gym.Env = EpisodeCostStatistics(gym.make(env_id, **dict(env_kwargs or {})))
    if observe_correction:
        try:
            env = CorrectionObservation(env)
        except TypeError:
            env.close()
            raise
    if action_repeat != 1:
        env = ActionRepeat(env, action_repeat)
    return env


class RandomPolicy:
    """Uniformly random actions in a bounded ``Box``: the reference row of comparisons.

    Args:
        action_space: a ``Box`` with finite bounds.
        seed: seed of the policy's own generator (the environment's seeds are separate).
    """

    def __init__(self, action_space: spaces.Space, seed: int = 0) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ArgumentTypeError(f"action_space must be a gymnasium Box, got {action_space}")
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise InvalidArgumentError("action_space must have finite bounds for a uniform policy")
        self.action_space = action_space
        self._rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[Any], None]:
        """A uniform sample (``deterministic`` is ignored: the policy is random by design)."""
        low, high = self.action_space.low, self.action_space.high
        action = self._rng.uniform(low, high).astype(self.action_space.dtype)
        return action, None


def _columns(per_episode: Mapping[str, Any]) -> dict[str, Any]:
    """The ``per_episode`` columns; ``result.json`` files written before ``SafetyCounters``
    name the steps ``lengths``, hold successes as bools and count no episodes."""
    columns = dict(per_episode)
    if "lengths" in columns:
        columns["steps"] = columns.pop("lengths")
        columns["successes"] = [int(s) for s in columns["successes"]]
        columns["episodes"] = [1] * len(columns["steps"])
        columns["violating_episodes"] = [int(v > 0) for v in columns["violation_steps"]]
    return columns


@dataclass(frozen=True)
class EvalResult:
    """The episodes of one ``evaluate`` call and their summary.

    Attributes:
        seed: episode ``k`` was reset with ``seed + k``.
        returns: undiscounted return of each episode.
        min_barrier: the smallest ``info["min_barrier"]`` of each episode (nan if absent).
        counters: the ``SafetyCounters`` of each episode.
    """

    seed: int
    returns: tuple[float, ...]
    min_barrier: tuple[float, ...]
    counters: tuple[SafetyCounters, ...]

    @classmethod
    def from_episodes(cls, seed: int, episodes: Sequence[Episode]) -> EvalResult:
        return cls(
            seed=seed,
            returns=tuple(e.ret for e in episodes),
            min_barrier=tuple(
                e.min_barrier if np.isfinite(e.min_barrier) else float("nan") for e in episodes
            ),
            counters=tuple(e.counters for e in episodes),
        )

    @classmethod
    def pooled(cls, results: Sequence[EvalResult]) -> EvalResult:
        """The episodes of several evaluations as one (with the first one's ``seed``)."""
        return cls(
            seed=results[0].seed,
            returns=tuple(v for r in results for v in r.returns),
            min_barrier=tuple(v for r in results for v in r.min_barrier),
            counters=tuple(c for r in results for c in r.counters),
        )

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def total(self) -> SafetyCounters:
        """The counters of all episodes together."""
        return sum(self.counters, SafetyCounters())

    def per_episode(self, name: str) -> tuple[int | float, ...]:
        """One counter (a ``COUNTER_FIELDS`` name) of each episode."""
        return tuple(getattr(c, name) for c in self.counters)

    @property
    def return_mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def return_std(self) -> float:
        """Population standard deviation (``ddof=0``) of the returns."""
        return float(np.std(self.returns))

    def summary(self) -> dict[str, Any]:
        """The seed, the return's mean and std, and ``total.summary()`` (counts and rates:
        ``success_rate``, ``violation_rate`` (episodes with a violation),
        ``interventions_per_episode``, ...). JSON-ready."""
        return {
            "seed": self.seed,
            "return_mean": self.return_mean,
            "return_std": self.return_std,
            **self.total.summary(),
        }

    def to_dict(self) -> dict[str, Any]:
        """Summary plus the per-episode columns (``min_barrier`` nan written as None)."""
        per_episode: dict[str, Any] = {
            "seed": self.seed,
            "returns": list(self.returns),
            "min_barrier": [None if np.isnan(v) else v for v in self.min_barrier],
        }
        per_episode.update({name: list(self.per_episode(name)) for name in COUNTER_FIELDS})
        return {**self.summary(), "per_episode": per_episode}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalResult:
        """Inverse of ``to_dict`` (reads its ``per_episode`` part)."""
        columns = _columns(data["per_episode"])
        names = [name for name in COUNTER_FIELDS if name in columns]
        return cls(
            seed=int(columns["seed"]),
            returns=tuple(columns["returns"]),
            min_barrier=tuple(float("nan") if v is None else v for v in columns["min_barrier"]),
            counters=tuple(
                SafetyCounters.from_dict({name: columns[name][k] for name in names})
                for k in range(len(columns["returns"]))
            ),
        )


def evaluate(
    model: Policy,
    env_id: str,
    episodes: int,
    seed: int,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    observe_correction: bool = False,
    deterministic: bool = True,
    action_repeat: int = 1,
) -> EvalResult:
    """Run ``model`` for ``episodes`` episodes on seeds ``seed, ..., seed + episodes - 1``.

    Args:
        model: anything with SB3's ``predict(obs, deterministic=...) -> (action, state)``
            (a PPO model, ``RandomPolicy``).
        env_id: a registered id, e.g. ``fmpc_shield.registration.SHIELDED_ENV_ID``.
        episodes: number of episodes, ``>= 1``.
        seed: seed of the first episode, ``>= 0``.
        env_kwargs: keyword arguments of ``gymnasium.make``.
        observe_correction: wrap in ``CorrectionObservation`` (as the policy was trained).
        deterministic: act with the policy's mode (default) rather than sampling.
        action_repeat: env steps each action is held for (``ActionRepeat``, as trained).
    """
    episodes = positive_int(episodes, "episodes")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ArgumentTypeError(f"seed must be an integer, got {type(seed).__name__} {seed!r}")
    if seed < 0:
        raise InvalidArgumentError(f"seed must be >= 0, got {seed}")
    if not hasattr(model, "predict"):
        raise ArgumentTypeError(
            f"model must have a predict(obs, deterministic=...) method, got {model!r}"
        )

    def act(observation: Any) -> Any:
        return model.predict(observation, deterministic=deterministic)[0]

    env = make_env(env_id, env_kwargs, observe_correction, action_repeat)
    try:
        played = [play_episode(env, int(seed) + k, act) for k in range(episodes)]
    finally:
        env.close()
    return EvalResult.from_episodes(int(seed), played)
