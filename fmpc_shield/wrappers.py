"""``FMPCShield``: the Gymnasium wrapper around ``fmpc_shield.shield.Shield``.

The wrapper holds no maths. Each step it checks the agent's action (where it enters), reads
the plant through the ``ShieldableEnv`` interface of the unwrapped environment, asks the
shield for a safe input, hands the plant that input (``fmpc_shield.interface.InputHandoff``)
and steps the chain below it with the matching action::

    action --check, clip into action_space--> --env.action_to_input_unchecked--> u_nominal
        --Shield.step_nominal_unchecked--> u --env.input_to_action_unchecked--> safe action
        --hand_over, then step--> env

The agent's action must have the action space's shape and be real and finite (``TypeError``
or ``ValueError`` naming ``action``); it is clipped into the plant's ``action_space`` bounds.
That is its one check and its one clip: a plant with ``UncheckedActionMaps`` (the package's
environments) maps it, and maps the certified input back, without checking them again, and the
plant applies the handed-over input as it is. A plant with only ``ShieldableEnv``'s maps gets
``action_to_input`` / ``input_to_action``, and ``Shield.step`` checks the input they give.

The keyword arguments are ``Shield``'s options (``fmpc_shield.shield.SHIELD_OPTIONS``, declared
once by its signature) and the wrapper's own ``correction_penalty``; the registered shielded
ids forward theirs here, and the bare id's keywords to the plant (``shielded_entry_point``).

``info["shield"]`` on every step, and at reset (the neutral values in the last column):

| key           | meaning                                                      | at reset    |
|---------------|--------------------------------------------------------------|-------------|
| `intervened`  | the applied action differs from the agent's (clipped) one    | False       |
| `correction`  | `|a_applied - a_agent|` in action units (the agent's clipped) | 0.0         |
| `xi`          | the FMPC-CBF slack at the optimum (nan when no QP was solved) | nan         |
| `status`      | the filter's `FilterStatus` value, e.g. `"optimal"`          | `"reset"`   |
| `infeasible`  | the filter's QP was not solved (a filter backup was used)    | False       |
| `solver_fault`| of those, the backend faulted (`FilterResult.solver_fault`)  | False       |
| `backup_used` | the gatekeeper flew a backup instead of the filter's input   | False       |
| `certified`   | the state had a certified backup (True with `certify=False`) | the start's |

The flags are Python ``bool``, ``correction`` and ``xi`` ``np.float64`` (``status`` a ``str``),
at reset and on every step (``fmpc_shield.envs.spec.SHIELD_INFO``).

Wall-clock timings are kept out of ``info`` (Gymnasium's checker compares infos of same-seed
runs); they are on ``FMPCShield.last_step_ms`` and ``FMPCShield.step_times_ms``.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from fmpc_shield._validate import finite_array, nonnegative_float
from fmpc_shield.certificates.committed import CommittedPath
from fmpc_shield.certificates.gatekeeper import GateResult
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError, ShieldBypassError
from fmpc_shield.interface import (
    InputHandoff,
    ShieldableEnv,
    UncheckedActionMaps,
    shield_step,
)
from fmpc_shield.shield import SHIELD_OPTIONS, Shield, ShieldResult, shield_options

__all__ = ["INTERVENTION_TOL", "FMPCShield", "shielded_entry_point"]

#: Action distance, in units of the action box's largest half-width, below which the shield
#: counts as not having intervened: above the QP's numerical noise (about 1e-5), below any
#: change that matters.
INTERVENTION_TOL = 1e-3


class FMPCShield(gym.Wrapper, RecordConstructorArgs):
    """Filter every action of an environment through the FMPC-CBF shield.

    Args:
        env: an environment whose ``unwrapped`` implements ``ShieldableEnv`` (any flat plant
            with a default backup policy, or pass ``backup``).
        correction_penalty: reward penalty per unit of ``correction`` (default 0), ``>= 0``.
        **options: the shield's options, ``Shield``'s keyword arguments after ``model`` and
            ``dt`` (which are the plant's): ``filter`` (``"fmpc_cbf"``, ``"ecbf"`` or an
            instance), ``backup``, ``certify``, ``margin``, ``weights``, ``filter_options``,
            with ``Shield``'s defaults and rules (``weights=None`` is ``"minimal"``, what
            ``agents`` trains with; a ``margin`` below ``backup.step_deviation(env.dt)`` is
            refused with ``certify``).

    Raises:
        TypeError: an unknown keyword argument (the message names it and lists the allowed
            ones), or an environment that is not a ``ShieldableEnv`` with a ``Box`` action space.
        ShieldBypassError: (a ``TypeError``) a shield under a shield: ``env`` is already
            shielded, or its plant has a shield attached (the message names the stack).
        ValueError: an option ``Shield`` refuses, or infinite action bounds.
    """

    def __init__(self, env: gym.Env, *, correction_penalty: float = 0.0, **options: Any) -> None:
        options = shield_options(options, "FMPCShield", also=("correction_penalty",))
        recorded = {**SHIELD_OPTIONS, **options, "correction_penalty": correction_penalty}
        RecordConstructorArgs.__init__(self, **recorded)  # every keyword, as env.spec shows
        gym.Wrapper.__init__(self, env)
        plant = env.unwrapped
        if not isinstance(plant, ShieldableEnv):
            raise ArgumentTypeError(
                f"FMPCShield needs an environment implementing fmpc_shield.interface."
                f"ShieldableEnv; {type(plant).__name__} does not"
            )
        space = plant.action_space
        if not isinstance(space, gym.spaces.Box):
            raise ArgumentTypeError(f"FMPCShield needs a Box action space, got {space}")
        self._low = np.asarray(space.low, dtype=np.float64)
        self._high = np.asarray(space.high, dtype=np.float64)
        if not (np.isfinite(self._low).all() and np.isfinite(self._high).all()):
            raise InvalidArgumentError(f"FMPCShield needs finite action bounds, got {space}")
        self.action_space = space  # the agent acts in the plant's action units
        half = 0.5 * float(np.max(self._high - self._low))
        self._intervention_tol = INTERVENTION_TOL * half
        self.correction_penalty = nonnegative_float(correction_penalty, "correction_penalty")
        self.shield = Shield(plant.model, plant.dt, **options)
        _refuse_a_shield_below(self.shield, env)
        #: The plant maps the checked action and the certified input without checking them.
        self._unchecked_maps = isinstance(plant, UncheckedActionMaps)
        plant.attach(self.shield.backup)
        self._route = _route(env)
        self.last_result: ShieldResult | None = None
        #: Wall time (ms) of the last shield step, and of every step since reset.
        self.last_step_ms: float = 0.0
        self.step_times_ms: list[float] = []

    @property
    def plant(self) -> ShieldableEnv:
        return self.env.unwrapped  # type: ignore[return-value]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.shield.reset()
        self.last_result = None
        self.step_times_ms = []
        self._set_overlay(None)
        obs, info = self.env.reset(seed=seed, options=options)
        plant = self.plant
        self._check_start(plant.state)
        certified = True
        if self.shield.certify:
            cert = self.shield.backup.certify(plant.state, plant.certification_barriers)
            certified = bool(np.any(cert))
        info = dict(info)
        info["shield"] = {  # the numbers np.float64 and the flags bool, as at every step
            "intervened": False,
            "correction": np.float64(0.0),
            "xi": np.float64(np.nan),
            "status": "reset",
            "infeasible": False,
            "solver_fault": False,
            "backup_used": False,
            "certified": certified,
        }
        return obs, info

    def step(self, action):
        plant = self.plant
        # the agent's action: its one check and its one clip (module docstring)
        agent_action = finite_array(action, "action", shape=self._low.shape)
        agent_action = np.clip(agent_action, self._low, self._high)
        x, barriers, cert = plant.state, plant.barriers, plant.certification_barriers
        if self._unchecked_maps:
            u_nominal = plant.action_to_input_unchecked(agent_action)  # type: ignore[attr-defined]
            result = self.shield.step_nominal_unchecked(x, u_nominal, barriers, cert)
            safe_action = plant.input_to_action_unchecked(result.u)  # type: ignore[attr-defined]
        else:
            result = self.shield.step(x, plant.action_to_input(agent_action), barriers, cert)
            safe_action = np.asarray(plant.input_to_action(result.u), dtype=np.float64)
        gate = result.gate
        known = None if result.next_state is None else gate.next_certified  # type: ignore[union-attr]
        committed, committed_clearance = self._committed(gate, result.next_state)
        handoff = InputHandoff(
            result.u, safe_action, x, result.next_state, self._route, known, committed,
            committed_clearance,
        )  # fmt: skip
        plant.hand_over(handoff)
        with shield_step(handoff):  # the plant tells a wrapper's extra step from a direct one
            obs, reward, terminated, truncated, info = self.env.step(safe_action)

        d = safe_action - agent_action
        correction = math.sqrt(float(d.dot(d)))  # np.linalg.norm's sum, without its calls
        self.last_result = result
        self.last_step_ms = result.step_ms
        self.step_times_ms.append(result.step_ms)
        self._set_overlay(result)
        info = dict(info)
        info["shield"] = {
            "intervened": correction > self._intervention_tol,
            "correction": np.float64(correction),
            "xi": np.float64(result.filter_result.xi),
            "status": result.status.value,
            "infeasible": bool(result.status.is_backup),
            "solver_fault": bool(result.filter_result.solver_fault),
            "backup_used": bool(result.backup_used),
            "certified": bool(result.certified),
        }
        reward = float(reward) - self.correction_penalty * correction
        return obs, reward, terminated, truncated, info

    def _committed(
        self, gate: GateResult | None, next_state: np.ndarray | None
    ) -> tuple[CommittedPath | None, float | None]:
        """What remains of the committed trajectory from the next state, and its clearance."""
        keeper = self.shield.gatekeeper
        pending = None if keeper is None or gate is None else keeper.pending()
        if pending is None or gate.trajectory is None:  # type: ignore[union-attr]
            return None, None
        if next_state is None:
            return None, None
        inputs, tail = pending
        path = CommittedPath(self.shield.backup, next_state, inputs, tail, self.shield.dt)  # type: ignore[arg-type]
        return path, gate.trajectory.clearance  # type: ignore[union-attr]

    def _check_start(self, x: np.ndarray) -> None:
        """The plant's start, checked once an episode where ``Shield.step`` would check every
        state (``FlatSystem.checked_state``): the trusted steps neither wrap its angles nor
        check its range, so the plant's reset must have done both (``BarrierEnv`` does).

        Raises:
            InvalidArgumentError: the start lies outside the model's range, or its angles
                are not wrapped into one period (``model.normalized_state`` changes it).
        """
        name = f"FMPCShield.reset: the start of {type(self.plant).__name__}, x = {x.tolist()}"
        if self.shield.model.checked_state(x, name) is not x:
            raise InvalidArgumentError(
                f"{name}, has an angle outside one period (model.normalized_state wraps it): "
                "the shield's steps take the plant's state as it is, and a heading of 1e15 "
                "rad cannot turn by one step's angle in floats; the environment's reset must "
                "wrap it (BarrierEnv's does)"
            )

    def _set_overlay(self, result: ShieldResult | None) -> None:
        """Hand the current polytope and plan to the environment's renderer, if it draws them."""
        plant = self.plant
        if not hasattr(plant, "render_overlay"):
            return
        fr = None if result is None else result.filter_result
        plant.render_overlay = {
            "polytope": None if fr is None else fr.polytope,
            "plan": None if fr is None or fr.z_plan is None else fr.z_plan[:, :2],
        }


def _refuse_a_shield_below(shield: Shield, env: gym.Env) -> None:
    """Raise ``ShieldBypassError`` when a shield already wraps ``env``: a shield under a shield
    hands the plant its own input after the outer one did, and the plant applies the last one
    handed over, which the outer gatekeeper never certified (``InputSlot``'s class docstring;
    the plant refuses a second ``attach`` too, for a shield on ``env.unwrapped``)."""
    inner = env
    while isinstance(inner, gym.Wrapper):
        if isinstance(inner, FMPCShield):
            route = " -> ".join([*_route(env), type(env.unwrapped).__name__])
            raise ShieldBypassError(
                f"a shield under a shield: {_named(shield)} cannot wrap an environment that "
                f"{_named(inner.shield)} shields already (below the new shield: {route}). The "
                "inner shield hands the plant its own input last, so the plant would apply an "
                "input the outer gatekeeper never certified. Use one shield: FMPCShield(env) on "
                "the unshielded env, with the options you want (filter=..., certify=...)"
            )
        inner = inner.env


def _named(shield: Shield) -> str:
    return f"FMPCShield(filter={shield.filter_name!r}, certify={shield.certify})"


def _route(env: gym.Env) -> tuple[str, ...]:
    """Names of the wrappers from ``env`` down to (not including) the unwrapped plant."""
    names = []
    while isinstance(env, gym.Wrapper):
        names.append(type(env).__name__)
        env = env.env
    return tuple(names)


def _keywords() -> list[inspect.Parameter]:
    """``FMPCShield``'s keyword arguments as parameters: ``Shield``'s options (its signature
    after ``model`` and ``dt``), then the wrapper's own ``correction_penalty``."""
    shield = list(inspect.signature(Shield).parameters.values())[2:]
    own = inspect.signature(FMPCShield.__init__).parameters["correction_penalty"]
    return [*(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in shield), own]


_ENV = inspect.Parameter("env", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=gym.Env)
#: What ``inspect.signature`` and ``help`` show for ``FMPCShield(env, **options)``: every keyword.
FMPCShield.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
    [_ENV, *_keywords()], return_annotation=None
)


#: ``view(config, env_keywords)``: the plant's config from the caller's (a constrained id's rule).
ConfigView = Callable[[Mapping[str, Any] | None, Mapping[str, Any]], Mapping[str, Any] | None]


def shielded_entry_point(
    plant: Callable[..., gym.Env],
    name: str,
    module: str,
    doc: str,
    view: ConfigView | None = None,
) -> Callable[..., FMPCShield]:
    """The entry point of a registered shielded id: ``plant(config=..., render_mode=..., **env)``
    inside ``FMPCShield(..., **shield)``.

    One keyword vocabulary: the keys of ``plant.default_config()`` (the bare id's keywords) go
    to the plant, ``FMPCShield``'s (``SHIELD_OPTIONS``, ``correction_penalty``) to the shield;
    a key of both (``margin``: the certificate's, the shield's once it attaches) goes to both
    (to the shield alone when None, the shield's default). Any other keyword raises
    ``ArgumentTypeError`` naming it and listing both vocabularies. ``view``, if given, makes
    the plant's config from the caller's and the env keywords (``constrained_config``).

    One signature serves every platform's id (``fmpc_shield.envs.car.ids.make_shielded_env``,
    ``fmpc_shield.envs.quadrotor.ids.make_shielded_quadrotor_env``); the function is named
    ``module.name`` so that Gymnasium's entry point string and pickling find it there.
    """
    defaults: dict[str, Any] = plant.default_config()  # type: ignore[attr-defined]
    shield_keys = (*SHIELD_OPTIONS, "correction_penalty")

    def entry_point(
        config: Mapping[str, Any] | None = None, render_mode: str | None = None, **keywords: Any
    ) -> FMPCShield:
        unknown = [k for k in keywords if k not in defaults and k not in shield_keys]
        if unknown:
            # Python's own words first: TorchRL's GymEnv passes frameskip=1 and drops it when
            # the error says "unexpected keyword argument 'frameskip'"
            raise ArgumentTypeError(
                f"{name}() got an unexpected keyword argument {unknown[0]!r} (unknown: "
                f"{unknown}); allowed: config, "
                f"render_mode; the shield's: {', '.join(shield_keys)}; the environment's "
                f"({getattr(plant, '__name__', plant)}.default_config() keys, as the bare id "
                f"takes them): {', '.join(defaults)}"
            )
        env = {
            k: v
            for k, v in keywords.items()
            if k in defaults and not (k in shield_keys and v is None)
        }
        shield = {k: v for k, v in keywords.items() if k in shield_keys}
        if view is not None:
            config = view(config, env)
        return FMPCShield(plant(config=config, render_mode=render_mode, **env), **shield)

    own = [p.name for p in _keywords()]
    shown = {**defaults, **((view(None, {}) or {}) if view is not None else {})}
    env_parameters = [
        inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, default=v)
        for k, v in shown.items()
        if k not in own
    ]
    entry_point.__name__ = entry_point.__qualname__ = name
    entry_point.__module__ = module
    entry_point.__doc__ = doc
    entry_point.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [
            inspect.Parameter("config", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=None),
            inspect.Parameter("render_mode", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=None),
            *_keywords(),
            *env_parameters,
        ]
    )
    return entry_point
