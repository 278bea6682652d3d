"""``TrainConfig``: everything one PPO run (with or without the shield, or PPO-Lagrangian)
depends on.

The defaults suit a 2-core CPU machine: one environment in the main process, one torch
thread, PPO's usual MLP hyperparameters with a 1024-step rollout. A config is a frozen,
validated value; ``to_dict``/``from_dict`` and ``to_json``/``from_json`` round-trip it
exactly, which is how ``fmpc_shield.agents.train`` saves it next to the model.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from fmpc_shield._validate import nonnegative_float, positive_float, positive_int, real_float
from fmpc_shield.agents.checks import (
    boolean,
    json_mapping,
    nonnegative_int,
    unit_interval,
)
from fmpc_shield.agents.multiplier import LAGRANGIAN_OPTION_KEYS, LagrangianParams
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.filters.fmpc import FILTER_WEIGHTS

__all__ = [
    "PLATFORMS",
    "PPO_ARGUMENTS",
    "SHIELDS",
    "SHIELD_OPTION_KEYS",
    "VEC_ENVS",
    "TrainConfig",
]

#: Shield variants: no shield, the paper's FMPC-CBF filter, the ECBF baseline filter. The one
#: ``--shield`` vocabulary of every script (``fmpc_shield.agents.cli.SHIELD_HELP``).
SHIELDS = ("off", "fmpc_cbf", "ecbf")
#: The environments a run trains on: the Ackermann car (``AckermannBarrierEnv``) or the
#: quadrotor (``QuadrotorBarrierEnv``), each with its four registered ids.
PLATFORMS = ("car", "quadrotor")
#: Vectorised-environment back ends of stable-baselines3.
VEC_ENVS = ("dummy", "subproc")
#: Keys ``TrainConfig.shield_options`` may hold (passed on to ``FMPCShield``).
SHIELD_OPTION_KEYS = ("margin", "filter_options", "backup")
#: ``TrainConfig`` fields that are ``stable_baselines3.PPO`` arguments of the same name.
PPO_ARGUMENTS = (
    "n_steps",
    "batch_size",
    "n_epochs",
    "learning_rate",
    "gamma",
    "gae_lambda",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
)


def _field_name(name: str) -> str:
    return f"TrainConfig.{name}"


@dataclass(frozen=True)
class TrainConfig:
    """One PPO training run.

    Attributes:
        platform: ``"car"`` (default) or ``"quadrotor"``, one of ``PLATFORMS``.
        shield: ``"off"`` (plain environment), ``"fmpc_cbf"`` (the paper's filter, eq. 11)
            or ``"ecbf"`` (the baseline filter), each inside ``FMPCShield``.
        certify: run the backup-circle gatekeeper after the filter (ignored when ``off``).
        correction_penalty: training reward penalty per unit of the shield's action
            correction, ``>= 0`` (needs a shield when ``> 0``). Evaluation leaves it out.
        observe_correction: append the shield's last action correction
            ``a_applied - a_agent`` to the observation
            (``fmpc_shield.agents.evaluate.CorrectionObservation``;
            needs a shield).
        filter_weights: the FMPC-CBF objective weights, a key of
            ``fmpc_shield.filters.fmpc.FILTER_WEIGHTS``: ``"minimal"`` (default: the paper's weights
            make the filter replace most of the agent's actions, and PPO behind it learns
            little; README, PPO section) or ``"paper"``. Used only when ``shield`` is
            ``"fmpc_cbf"``; ``eta``/``eps`` in ``shield_options["filter_options"]`` override
            them.
        shield_options: extra ``FMPCShield`` arguments; keys among ``SHIELD_OPTION_KEYS``
            (``margin``, ``filter_options``).
        cost_limit: None (default) trains PPO on the reward. A number ``d >= 0`` trains
            PPO-Lagrangian (``fmpc_shield.agents.lagrangian``) on the constrained view of the
            environment (a violation is a cost, ``info["cost"]``, and neither ends the episode
            nor enters the reward) against ``d`` on the mean episode cost; evaluation stays on
            the default environment and reward.
        lagrangian_options: the multiplier's update, keys among
            ``fmpc_shield.agents.multiplier.LAGRANGIAN_OPTION_KEYS`` (``kp``, ``ki``, ``kd``,
            ``multiplier_max``, ``multiplier_init``; defaults in ``LagrangianParams``); needs
            ``cost_limit``.
        env_config: the ``config`` mapping of the platform's env (empty: its defaults).
        total_timesteps: environment steps to train for, ``>= 1``; PPO rounds it up to a
            whole number of rollouts of ``n_steps * n_envs`` steps.
        seed: seed of torch, numpy, Python and the training environments (env ``i`` gets
            ``seed + i``), ``>= 0``.
        n_envs: parallel training environments, ``>= 1``.
        action_repeat: env steps each of the agent's actions is held for, ``>= 1``
            (``fmpc_shield.agents.action_repeat.ActionRepeat``, outside the shield, which
            still filters every env step; in training and evaluation). Step counts
            (``total_timesteps``, ``eval_freq``, curves) stay env steps: the agent acts
            ``total_timesteps / action_repeat`` times (a held action stops early at an
            episode's end, so the safety counters' exact count can be a little lower).
        vec_env: ``"dummy"`` (all in this process) or ``"subproc"`` (one process each).
        n_steps: steps per environment per rollout, ``>= 2``.
        batch_size: PPO minibatch size, ``>= 2`` and ``<= n_steps * n_envs``.
        n_epochs: PPO epochs per rollout, ``>= 1``.
        learning_rate: Adam step size, ``> 0``.
        gamma: discount, in ``(0, 1]``.
        gae_lambda: GAE parameter, in ``[0, 1]``.
        clip_range: PPO ratio clip, ``> 0``.
        ent_coef: entropy bonus weight, ``>= 0``.
        vf_coef: value-loss weight, ``> 0``.
        max_grad_norm: gradient-norm clip, ``> 0``.
        net_arch: hidden layer widths of both the policy and the value MLP.
        log_std_init: the Gaussian policy's initial log standard deviation (in action units;
            SB3's default 0 explores with std 1 over the ``[-1, 1]`` box, which tips a
            quadrotor over within about 30 steps).
        eval_freq: evaluate every this many environment steps (at the start of the first
            rollout at or past each multiple, and always once after training); ``0``
            evaluates only after training.
        n_eval_episodes: episodes per evaluation, ``>= 1``.
        eval_seed: evaluation episode ``k`` is reset with seed ``eval_seed + k``; every
            evaluation of every run uses the same episodes, so variants are compared on the
            same barrier layouts. ``>= 0``.
        out: output directory (model, config, logs).
        torch_threads: ``torch.set_num_threads`` value, ``>= 1``.
        progress_bar: show a tqdm progress bar on stderr while training.
        verbose: also write SB3's log table to stdout.
    """

    platform: str = "car"
    shield: str = "fmpc_cbf"
    certify: bool = True
    correction_penalty: float = 0.0
    observe_correction: bool = False
    filter_weights: str = "minimal"
    shield_options: dict[str, Any] = field(default_factory=dict)
    cost_limit: float | None = None
    lagrangian_options: dict[str, Any] = field(default_factory=dict)
    env_config: dict[str, Any] = field(default_factory=dict)
    total_timesteps: int = 200_000
    seed: int = 0
    n_envs: int = 1
    action_repeat: int = 1
    vec_env: str = "dummy"
    n_steps: int = 1024
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0
    eval_freq: int = 25_000
    n_eval_episodes: int = 10
    eval_seed: int = 1_000_000
    out: str = "runs/ppo"
    torch_threads: int = 1
    progress_bar: bool = False
    verbose: bool = False

    def __post_init__(self) -> None:
        f = _field_name
        put = object.__setattr__
        if not isinstance(self.platform, str) or self.platform not in PLATFORMS:
            raise InvalidArgumentError(
                f"{f('platform')} must be one of {PLATFORMS}, got {self.platform!r}"
            )
        if not isinstance(self.shield, str) or self.shield not in SHIELDS:
            raise InvalidArgumentError(
                f"{f('shield')} must be one of {SHIELDS}, got {self.shield!r}"
            )
        if not isinstance(self.vec_env, str) or self.vec_env not in VEC_ENVS:
            raise InvalidArgumentError(
                f"{f('vec_env')} must be one of {VEC_ENVS}, got {self.vec_env!r}"
            )
        if not isinstance(self.filter_weights, str) or self.filter_weights not in FILTER_WEIGHTS:
            raise InvalidArgumentError(
                f"{f('filter_weights')} must be one of {tuple(FILTER_WEIGHTS)}, "
                f"got {self.filter_weights!r}"
            )
        for name in ("certify", "observe_correction", "progress_bar", "verbose"):
            put(self, name, boolean(getattr(self, name), f(name)))
        put(
            self,
            "correction_penalty",
            nonnegative_float(self.correction_penalty, f("correction_penalty")),
        )
        if self.shield == "off" and self.correction_penalty > 0.0:
            raise InvalidArgumentError(
                f"{f('correction_penalty')} must be 0 when shield is 'off' (there is no "
                f"correction to penalise), got {self.correction_penalty}"
            )
        if self.shield == "off" and self.observe_correction:
            raise InvalidArgumentError(
                f"{f('observe_correction')} needs a shield; it must be False when shield is 'off'"
            )
        options = json_mapping(self.shield_options, f("shield_options"))
        unknown = sorted(set(options) - set(SHIELD_OPTION_KEYS))
        if unknown:
            raise InvalidArgumentError(
                f"{f('shield_options')} keys must be among {SHIELD_OPTION_KEYS}, got {unknown}"
            )
        if "margin" in options:
            options["margin"] = nonnegative_float(options["margin"], f("shield_options['margin']"))
        if "backup" in options and not isinstance(options["backup"], str):
            raise ArgumentTypeError(
                f"{f('shield_options')}['backup'] must be a backup family's name (a str), got "
                f"{options['backup']!r}"
            )
        if "filter_options" in options and not isinstance(options["filter_options"], dict):
            raise ArgumentTypeError(f"{f('shield_options')}['filter_options'] must be a dict")
        put(self, "shield_options", options)
        self._check_lagrangian()
        put(self, "env_config", json_mapping(self.env_config, f("env_config")))

        for name in (
            "total_timesteps", "n_envs", "action_repeat", "n_epochs", "n_eval_episodes",
            "torch_threads",
        ):  # fmt: skip
            put(self, name, positive_int(getattr(self, name), f(name)))
        for name in ("seed", "eval_freq", "eval_seed"):
            put(self, name, nonnegative_int(getattr(self, name), f(name)))
        put(self, "n_steps", positive_int(self.n_steps, f("n_steps")))
        if self.n_steps < 2:
            raise InvalidArgumentError(f"{f('n_steps')} must be >= 2, got {self.n_steps}")
        put(self, "batch_size", positive_int(self.batch_size, f("batch_size")))
        if self.batch_size < 2:
            raise InvalidArgumentError(
                f"{f('batch_size')} must be >= 2 (advantages are normalised per minibatch), "
                f"got {self.batch_size}"
            )
        buffer = self.n_steps * self.n_envs
        if self.batch_size > buffer:
            raise InvalidArgumentError(
                f"{f('batch_size')} must be <= n_steps * n_envs = {buffer}, got {self.batch_size}"
            )

        for name in ("learning_rate", "clip_range", "vf_coef", "max_grad_norm"):
            put(self, name, positive_float(getattr(self, name), f(name)))
        put(self, "ent_coef", nonnegative_float(self.ent_coef, f("ent_coef")))
        put(self, "gamma", unit_interval(self.gamma, f("gamma"), open_low=True))
        put(self, "log_std_init", real_float(self.log_std_init, f("log_std_init")))
        put(self, "gae_lambda", unit_interval(self.gae_lambda, f("gae_lambda"), open_low=False))

        arch = self.net_arch
        if isinstance(arch, (str, bytes)) or not hasattr(arch, "__iter__"):
            raise ArgumentTypeError(
                f"{f('net_arch')} must be a sequence of layer widths, got {arch!r}"
            )
        arch = tuple(arch)
        if len(arch) == 0:
            raise InvalidArgumentError(f"{f('net_arch')} must have at least one hidden layer")
        put(self, "net_arch", tuple(positive_int(w, f("net_arch") + " entries") for w in arch))

        if not isinstance(self.out, (str, Path)):
            raise ArgumentTypeError(
                f"{f('out')} must be a path (str), got {type(self.out).__name__}"
            )
        put(self, "out", str(self.out))
        if not self.out:
            raise InvalidArgumentError(f"{f('out')} must be a non-empty path")

    def _check_lagrangian(self) -> None:
        f, put = _field_name, object.__setattr__
        if self.cost_limit is not None:
            put(self, "cost_limit", nonnegative_float(self.cost_limit, f("cost_limit")))
        options = json_mapping(self.lagrangian_options, f("lagrangian_options"))
        unknown = sorted(set(options) - set(LAGRANGIAN_OPTION_KEYS))
        if unknown:
            raise InvalidArgumentError(
                f"{f('lagrangian_options')} keys must be among {LAGRANGIAN_OPTION_KEYS}, "
                f"got {unknown}"
            )
        if options and self.cost_limit is None:
            raise InvalidArgumentError(
                f"{f('lagrangian_options')} configure PPO-Lagrangian; they need a cost_limit"
            )
        if self.cost_limit is not None:
            try:
                LagrangianParams(cost_limit=self.cost_limit, **options)
            except (TypeError, ValueError) as exc:
                kind = InvalidArgumentError if isinstance(exc, ValueError) else ArgumentTypeError
                raise kind(f"{f('lagrangian_options')}: {exc}") from exc
        put(self, "lagrangian_options", options)

    # ----------------------------------------------------------------------------------------
    @property
    def shielded(self) -> bool:
        """True unless ``shield == "off"``."""
        return self.shield != "off"

    @property
    def lagrangian(self) -> bool:
        """True when the run is PPO-Lagrangian (``cost_limit`` set)."""
        return self.cost_limit is not None

    def lagrangian_params(self) -> LagrangianParams:
        """The multiplier's ``LagrangianParams`` (a PPO-Lagrangian config only)."""
        if self.cost_limit is None:
            raise InvalidArgumentError(
                "lagrangian_params: this config has no cost_limit (plain PPO)"
            )
        return LagrangianParams(cost_limit=self.cost_limit, **self.lagrangian_options)

    @property
    def rollout_size(self) -> int:
        """Environment steps per PPO rollout, ``n_steps * n_envs * action_repeat``."""
        return self.n_steps * self.n_envs * self.action_repeat

    @property
    def effective_timesteps(self) -> int:
        """``total_timesteps`` rounded up to whole rollouts: the steps PPO actually takes."""
        size = self.rollout_size
        return -(-self.total_timesteps // size) * size

    def ppo_arguments(self) -> dict[str, Any]:
        """The ``PPO_ARGUMENTS`` fields, as ``stable_baselines3.PPO`` keyword arguments."""
        return {name: getattr(self, name) for name in PPO_ARGUMENTS}

    def replace(self, **changes: Any) -> TrainConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (``net_arch`` as a list)."""
        data = asdict(self)
        data["net_arch"] = list(self.net_arch)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys are an error, missing ones take defaults."""
        if not isinstance(data, Mapping):
            raise ArgumentTypeError(
                f"TrainConfig.from_dict needs a mapping, got {type(data).__name__}"
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InvalidArgumentError(f"TrainConfig has no fields {unknown}")
        kwargs = dict(data)
        if isinstance(kwargs.get("net_arch"), list):
            kwargs["net_arch"] = tuple(kwargs["net_arch"])
        return cls(**kwargs)

    def to_json(self, path: str | Path) -> Path:
        """Write the config as JSON to ``path``; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def from_json(cls, path: str | Path) -> TrainConfig:
        """Read a config written by ``to_json``."""
        return cls.from_dict(json.loads(Path(path).read_text()))
