"""Command-line options shared by the scripts (``train_ppo``, ``compare_shield``,
``shield_rollouts``).

Each ``add_*`` function adds one group of options whose defaults are ``TrainConfig``'s;
``config_fields(args)`` maps them back to ``TrainConfig`` field names, so the training scripts
build their configs from the same parsing. One ``--shield`` vocabulary (``SHIELDS``: ``off``,
``fmpc_cbf``, ``ecbf``) and one default for the FMPC-CBF objective weights (``minimal``; the
paper's tables pass ``--filter-weights paper``) hold in every script and in ``TrainConfig``.

A bad value is refused before any run starts, with a message that names it and what is
allowed (the scripts turn the ``ValueError``/``TypeError`` into argparse's ``error:`` and exit
status 2): ``parse_env_config`` names a missing file or bad JSON, ``TrainConfig`` its fields,
``fmpc_shield.agents.variants.parse_variants`` the variants, and ``check_envs`` makes and
resets each environment the runs will train and be evaluated on, so that a config key or value
the environment refuses is reported here and not in a worker minutes later.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from fmpc_shield.agents.config import SHIELDS, TrainConfig
from fmpc_shield.agents.evaluate import make_env
from fmpc_shield.agents.train import env_spec
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.filters.fmpc import FILTER_WEIGHTS

__all__ = [
    "SHIELD_HELP",
    "WEIGHTS_HELP",
    "add_env_config_argument",
    "add_eval_arguments",
    "add_filter_weights_argument",
    "add_lagrangian_arguments",
    "add_ppo_arguments",
    "add_shield_arguments",
    "add_shield_choice",
    "check_envs",
    "config_fields",
    "lagrangian_options",
    "parse_env_config",
]

_DEFAULTS = TrainConfig()

#: What each ``--shield`` value means (the same in every script).
SHIELD_HELP = (
    "off: no shield; fmpc_cbf: the FMPC-CBF filter (the paper's eq. 11) and the backup "
    "certificate; ecbf: the ECBF baseline filter and the certificate"
)
#: What ``--filter-weights`` means (the same in every script).
WEIGHTS_HELP = (
    "FMPC-CBF objective weights (fmpc_shield.filters.fmpc.FILTER_WEIGHTS): minimal = minimal "
    "intervention (eta 1e4, eps 10; what agents train with), paper = the paper's Section V "
    "weights (eta 1e-4, eps 2000; pass it for the paper's tables); used only with fmpc_cbf"
)


def add_shield_choice(p: argparse.ArgumentParser, default: str = _DEFAULTS.shield) -> None:
    """``--shield``, one of ``SHIELDS``."""
    p.add_argument("--shield", choices=SHIELDS, default=default, help=SHIELD_HELP)


def add_filter_weights_argument(p: Any) -> None:
    """``--filter-weights``, a key of ``FILTER_WEIGHTS`` (default ``TrainConfig``'s: minimal)."""
    p.add_argument(
        "--filter-weights",
        choices=tuple(FILTER_WEIGHTS),
        default=_DEFAULTS.filter_weights,
        help=WEIGHTS_HELP,
    )


def add_shield_arguments(p: argparse.ArgumentParser) -> None:
    """Certificate, FMPC-CBF weights, correction penalty and correction observation."""
    g = p.add_argument_group("shield")
    g.add_argument(
        "--no-certify",
        action="store_true",
        help="run the filter without the backup-circle gatekeeper",
    )
    add_filter_weights_argument(g)
    g.add_argument(
        "--correction-penalty",
        type=float,
        default=_DEFAULTS.correction_penalty,
        help="training reward penalty per unit of shield correction",
    )
    g.add_argument(
        "--observe-correction",
        action="store_true",
        help="append the shield's last action correction to the observation",
    )
    g.add_argument(
        "--backup",
        default=None,
        help="the shield's backup family by name (the car: arcs, the default, committed "
        "trajectories; circles, the one-step gate's two rings: the ablation)",
    )


def add_ppo_arguments(p: argparse.ArgumentParser) -> None:
    """PPO's rollout length, minibatch, epochs, learning rate, discount, entropy bonus, initial
    exploration and the agent's period (``--action-repeat``)."""
    g = p.add_argument_group("PPO")
    g.add_argument("--n-steps", type=int, default=_DEFAULTS.n_steps, help="PPO rollout length")
    g.add_argument("--batch-size", type=int, default=_DEFAULTS.batch_size, help="PPO minibatch")
    g.add_argument("--n-epochs", type=int, default=_DEFAULTS.n_epochs, help="PPO epochs")
    g.add_argument("--learning-rate", type=float, default=_DEFAULTS.learning_rate)
    g.add_argument("--gamma", type=float, default=_DEFAULTS.gamma)
    g.add_argument("--ent-coef", type=float, default=_DEFAULTS.ent_coef)
    g.add_argument(
        "--log-std-init",
        type=float,
        default=_DEFAULTS.log_std_init,
        help="initial log std of the Gaussian policy (0: std 1 over the action box)",
    )
    g.add_argument("--action-repeat", type=int, default=_DEFAULTS.action_repeat,
                   help="env steps each action is held for (the shield still filters every "
                   "step); step counts stay env steps")  # fmt: skip


#: ``--<option>`` flags of ``TrainConfig.lagrangian_options`` (None: ``LagrangianParams``'
#: default).
_LAGRANGIAN_FLAGS = {
    "pid_kp": "kp",
    "pid_ki": "ki",
    "pid_kd": "kd",
    "multiplier_max": "multiplier_max",
}


def add_lagrangian_arguments(
    p: argparse.ArgumentParser, *, cost_limit: float | None, cost_limit_help: str
) -> None:
    """``--cost-limit`` and the multiplier's PID gains and cap (PPO-Lagrangian)."""
    g = p.add_argument_group(
        "PPO-Lagrangian (PID multiplier, Stooke et al. 2020; fmpc_shield.agents.multiplier)"
    )
    g.add_argument("--cost-limit", type=float, default=cost_limit, help=cost_limit_help)
    g.add_argument("--pid-kp", type=float, default=None, help="proportional gain (default 0.1)")
    g.add_argument("--pid-ki", type=float, default=None, help="integral gain (default 0.01)")
    g.add_argument("--pid-kd", type=float, default=None, help="derivative gain (default 0.01)")
    g.add_argument(
        "--multiplier-max", type=float, default=None, help="cap of the multiplier (default 100)"
    )


def lagrangian_options(args: argparse.Namespace) -> dict[str, float]:
    """The ``TrainConfig.lagrangian_options`` the gains and cap flags give."""
    return {
        key: getattr(args, flag)
        for flag, key in _LAGRANGIAN_FLAGS.items()
        if getattr(args, flag, None) is not None
    }


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """How often and on which episodes the policy is evaluated."""
    g = p.add_argument_group("evaluation")
    g.add_argument(
        "--eval-freq", type=int, default=_DEFAULTS.eval_freq, help="env steps; 0: only at the end"
    )
    g.add_argument("--eval-episodes", type=int, default=_DEFAULTS.n_eval_episodes)
    g.add_argument("--eval-seed", type=int, default=_DEFAULTS.eval_seed)


def add_env_config_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--env-config",
        type=str,
        default=None,
        help="JSON object (or path to a JSON file) for the environment's config",
    )


#: What ``--env-config`` takes, for its messages.
_ENV_CONFIG_RULE = (
    "give a JSON object inline (e.g. '{\"moving\": true}') or the path of a JSON file holding one"
)


def parse_env_config(text: str | None) -> dict[str, Any]:
    """``--env-config``: inline JSON or a path to a JSON file holding an object.

    Raises:
        InvalidArgumentError: a path that is no file (and no JSON either), a file or text that
            is not valid JSON, or JSON that is not an object; the message names the value.
    """
    if text is None:
        return {}
    path = Path(text)
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InvalidArgumentError(
                f"--env-config {text}: the file is not readable JSON ({exc}); {_ENV_CONFIG_RULE}"
            ) from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            if text.lstrip()[:1] in ("{", "["):
                raise InvalidArgumentError(
                    f"--env-config {text!r} is not valid JSON ({exc}); {_ENV_CONFIG_RULE}"
                ) from None
            what = "a directory" if path.exists() else "no such file"
            raise InvalidArgumentError(
                f"--env-config {text!r}: {what}, and not inline JSON either; {_ENV_CONFIG_RULE}"
            ) from None
    if not isinstance(data, dict):
        raise InvalidArgumentError(
            f"--env-config {text!r} must be a JSON object (the environment's config keys), got "
            f"{type(data).__name__}"
        )
    return data


def check_envs(configs: Iterable[TrainConfig], *, train: bool = True) -> None:
    """Make and reset (then close) every distinct environment that ``configs`` train (unless
    not ``train``) and are evaluated on (``env_spec``), so that what an environment refuses (an
    unknown config key, a value out of range, a shield option) is reported before any run
    starts.

    Raises:
        InvalidArgumentError: an environment refused its settings; the message names the id and
            the environment's own message (the key or value, and what is allowed).
    """
    seen: set[str] = set()
    for config in configs:
        uses = ((False, config.seed), (True, config.eval_seed))
        for evaluation, seed in uses if train else uses[1:]:
            env_id, kwargs = env_spec(config, evaluation=evaluation)
            key = json.dumps([env_id, kwargs], sort_keys=True, default=repr)
            if key in seen:
                continue
            seen.add(key)
            try:
                env = make_env(env_id, kwargs, config.observe_correction, config.action_repeat)
                try:
                    env.reset(seed=seed)
                finally:
                    env.close()
            except (TypeError, ValueError) as exc:
                raise InvalidArgumentError(f"{env_id} refuses these settings: {exc}") from exc


def config_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The ``TrainConfig`` fields the shared options set (shield options as given: a caller
    training an unshielded variant resets ``correction_penalty`` and ``observe_correction``)."""
    return {
        "certify": not args.no_certify,
        "filter_weights": args.filter_weights,
        "correction_penalty": args.correction_penalty,
        "observe_correction": args.observe_correction,
        "n_steps": args.n_steps,
        "batch_size": args.batch_size,
        "n_epochs": args.n_epochs,
        "learning_rate": args.learning_rate,
        "gamma": args.gamma,
        "ent_coef": args.ent_coef,
        "log_std_init": args.log_std_init,
        "action_repeat": args.action_repeat,
        "eval_freq": args.eval_freq,
        "n_eval_episodes": args.eval_episodes,
        "eval_seed": args.eval_seed,
        "env_config": parse_env_config(args.env_config),
        "lagrangian_options": lagrangian_options(args),
        "shield_options": {} if args.backup is None else {"backup": args.backup},
    }
