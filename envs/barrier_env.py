"""``BarrierEnv``: the skeleton both barrier environments share (reset, step, the shield's view).

The Ackermann car (``fmpc_shield.envs.car.env``) and the quadrotor
(``fmpc_shield.envs.quadrotor.env``) run the same episode: a scene drawn at reset (or given),
barriers that move and appear over time (a ``BarrierTimeline``), an action mapped onto the
input box or the shield's certified input applied bit for bit (``InputSlot``), the path of the
step checked against the barriers, then reward, episode end and info. This class holds that
loop once and the ``fmpc_shield.interface.ShieldableEnv`` attributes; a platform supplies what
differs:

* the wiring, as class attributes: ``_scene_type`` (what ``options["scene"]`` must be),
  ``_episode_type`` (its ``BarrierTimeline`` subclass), ``_path_type`` (the step's path,
  ``.of(model, x, u, dt)``), ``_position_dim`` (how much of the state is the position);
* the builders: ``_split_config``, ``_make_model``, ``_make_observer``, ``_generate_scene``,
  ``_check_start``, ``_renderer_type``;
* the measurements: ``_input`` (a clipped action's input), ``_goal_distance``, ``_judge``,
  ``_observation``, ``frame``, and the public ``action_to_input`` / ``input_to_action``;
* the named hooks, each with a shared default: ``_reward``, ``_terminated``, ``_info`` (whose
  per-platform entries come from ``_state_info``), ``_check_steppable``.

Every hook reads the episode through the attributes set by ``_start``: ``_x`` (the state),
``_world`` (the ``BarrierTimeline``), ``_steps``, ``_distance`` (to the goal), ``_prev_action``
and ``_trail``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any, ClassVar, Generic, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.barriers import Barrier
from fmpc_shield.certificates.backup import BackupPolicy, default_backup
from fmpc_shield.envs.events import BarrierTimeline
from fmpc_shield.envs.scenes import requested_scene
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.interface import InputHandoff, InputSlot

__all__ = ["BarrierEnv"]

Array = NDArray[np.float64]
#: The platform's scene type (``Scene``, ``QuadrotorScene``).
SceneT = TypeVar("SceneT")


class BarrierEnv(gym.Env, Generic[SceneT]):
    """A flat system among barriers, as a Gymnasium env (module docstring: what a platform
    supplies). Not registered itself: ``AckermannBarrierEnv`` and ``QuadrotorBarrierEnv`` are.

    Args:
        config: overrides of ``default_config()`` (unknown keys raise ``ValueError``).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        **overrides: more overrides, applied after ``config``.

    Attributes:
        model: the plant model (``_make_model``).
        dt: control period (s); each input is held for ``dt`` (``model.step``).
        config: the full configuration in use (every key of ``default_config()``).
        env_config: the environment's own keys, validated (``_split_config``).
        scene_config: the scene generator's keys, validated.
        render_overlay: what the shield asks the renderer to draw (polytope, plan).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}  # noqa: RUF012

    #: What ``reset(options={"scene": ...})`` accepts.
    _scene_type: ClassVar[type]
    #: The episode's barriers over time, built by ``_start``.
    _episode_type: ClassVar[type[BarrierTimeline]]
    #: The path of one step: ``_path_type.of(model, x, u, dt)`` for ``world.path.violated``.
    _path_type: ClassVar[Any]
    #: Leading state entries that are the position (the trail keeps them).
    _position_dim: ClassVar[int]

    def __init__(
        self,
        config: Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        self.env_config, self.scene_config, self.config = self._split_config(config, overrides)
        modes = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise InvalidArgumentError(
                f"render_mode must be None or one of {modes}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.dt = self.env_config.dt
        self.model = self._make_model()
        self._certificate: BackupPolicy = default_backup(
            self.model, dt=self.dt, margin=self.scene_config.margin
        )
        #: A scene every reset runs unless given one (the car's paper scene), else None.
        self._fixed_scene: SceneT | None = None
        self._observer = self._make_observer()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.model.input_dim,), dtype=np.float32)
        self.observation_space = self._observer.space
        self.render_overlay: dict[str, Any] = {"polytope": None, "plan": None}
        self._renderer: Any = None
        self._slot = InputSlot()
        self._reset_called = False
        # The episode, set by _start (at reset, or a placeholder before it): None until then.
        self._world: BarrierTimeline = None  # type: ignore[assignment]
        self._x: Array = np.zeros(self.model.state_dim)
        self._steps = 0
        self._distance = 0.0
        self._prev_action = np.zeros(self.model.input_dim)
        self._trail: list[Array] = []

    # ---------------------------------------------------------------- ShieldableEnv interface

    @property
    def state(self) -> Array:
        """The plant's state (a copy; its layout is the model's)."""
        self._episode()
        return self._x.copy()

    @property
    def time(self) -> float:
        """Time (s) since reset."""
        return self._steps * self.dt

    @property
    def scene(self) -> SceneT:
        """The current episode's scene."""
        return self._episode().scene  # type: ignore[return-value]

    @property
    def goal(self) -> Array:
        """Goal position (m), a copy."""
        return self.scene.goal.copy()  # type: ignore[attr-defined]

    @property
    def barriers(self) -> tuple[Barrier, ...]:
        """The barriers now: arena, static, moving at the current time, appeared so far."""
        return self._episode().barriers

    @property
    def certification_barriers(self) -> tuple[Barrier, ...]:
        """What a backup must clear from now on (moving barriers: their ``KnownMotion`` now)."""
        return self._episode().certification_barriers

    @property
    def events(self) -> BarrierTimeline:
        """This episode's barriers and event counts (``fmpc_shield.envs.events``)."""
        return self._episode()

    def action_to_input(self, action: ArrayLike) -> Array:
        """The input of ``action`` (clipped into ``[-1, 1]`` first), over leading axes."""
        raise NotImplementedError

    def input_to_action(self, u: ArrayLike) -> Array:
        """The inverse of ``action_to_input`` on the box (unclipped)."""
        raise NotImplementedError

    def attach(self, certificate: BackupPolicy) -> None:
        """A shield wraps this env: every step now needs its handoff, and appearing barriers
        are admitted with the shield's certificate (its margin). A second shield is refused
        (``ShieldBypassError``, ``InputSlot.attach``)."""
        if not isinstance(certificate, BackupPolicy):
            raise ArgumentTypeError(
                f"attach: certificate must be a BackupPolicy, got {type(certificate).__name__}"
            )
        name, margin = type(certificate).__name__, f"{certificate.margin:g} m"
        self._slot.attach(f"the shield certifying with {name} (margin {margin})")
        self._certificate = certificate

    def hand_over(self, handoff: InputHandoff) -> None:
        """Hold the shield's certified input for the next ``step``."""
        self._slot.put(handoff)

    # ------------------------------------------------------------------------ gym interface

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode: a new random scene (drawn from ``self.np_random``), the fixed
        scene if the platform has one, or ``options["scene"]`` (the last two with the start's
        angles wrapped, ``model.normalized_state``, then checked by ``_check_start``)."""
        super().reset(seed=seed)
        self._slot.clear()
        scene = requested_scene(options, self._fixed_scene, self._scene_type)
        if scene is None:  # drawn scenes are certified by construction, their angles in range
            scene = self._draw_scene(self.np_random)
        else:  # a start heading of 1e15 rad could not turn (its float spacing is 0.125 rad)
            x0 = self.model.normalized_state(scene.x0)
            scene = scene if x0 is scene.x0 else replace(scene, x0=x0)
            self._check_start(scene, self.model, self._certificate)
        self._start(scene)
        self._reset_called = True
        h_min, violation, success = self._judge()
        info = self._info(violation, violation, h_min, success)
        if self.render_mode == "human":
            self.render()
        return self._observation(), info

    def step(
        self, action: ArrayLike
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Apply ``action_to_input(action)`` for ``dt`` (``model.step``), or the input a shield
        handed over; check the path of the step; process the appear events due by the new
        time."""
        x = self._x
        handoff = self._slot.take(action, x)  # taken first: a refused step leaves none pending
        self._check_steppable()
        self._handoff = handoff  # what the shield certified (None: unshielded)
        if handoff is None:
            a = np.clip(finite_array(action, "action", shape=self.action_space.shape), -1.0, 1.0)
            u, nxt, known = self._input(a), None, None
        else:  # the certified input, applied as certified (no round trip through the action)
            a = handoff.action  # the action of an input inside the box: in [-1, 1] as it is
            u, nxt, known = handoff.u, handoff.next_state, handoff.next_certified
        self._x = self.model.step(x, u, self.dt) if nxt is None else nxt.copy()
        # the path against the barriers during the step, before events add any at its end
        path = self._path_type.of(self.model, x, u, self.dt)
        path_hit = self._world.path.violated(path, self.time)
        self._steps += 1
        self._prev_action = a
        if self.render_mode is not None:  # the trail is drawn only
            self._trail.append(self._x[: self._position_dim].copy())
        committed = handoff.committed if handoff else None  # what the guard keeps clear
        self._world.advance(self.time, self._x, self._certificate, known, committed)

        previous = self._distance
        self._distance = self._goal_distance()
        h_min, sampled, success = self._judge()
        violation = path_hit or sampled
        reward = self._reward(previous, self._distance, success, violation)
        terminated = self._terminated(success, violation)
        truncated = False  # the registered TimeLimit truncates (the platform's Episode end)
        info = self._info(violation, sampled, h_min, success)
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> NDArray[np.uint8] | None:
        """Draw the scene: an RGB array (``"rgb_array"``) or the pyplot window (``"human"``)."""
        if self.render_mode is None:
            gym.logger.warn(
                'render() without a render_mode: pass render_mode="rgb_array" or "human"'
            )
            return None
        if self._renderer is None:
            size, fps = self.env_config.render_size, self.metadata["render_fps"]
            self._renderer = self._renderer_type()(self.render_mode, size, fps)
        return self._renderer.render(self.frame())

    def frame(self) -> Any:
        """What a rendered picture shows now (the platform's frame type)."""
        raise NotImplementedError

    def _frame_fields(self) -> dict[str, Any]:
        """The fields every platform's frame has: the scene at the current time, the state,
        the appeared barriers, the goal radius and the shield's overlay."""
        world = self._episode()
        return {
            "scene": world.scene,
            "time": self.time,
            "state": self._x,
            "appeared": world.appeared,
            "goal_radius": self.scene_config.goal_radius,
            "overlay": self.render_overlay or {},
        }

    def close(self) -> None:
        """Release the figure."""
        if self._renderer is not None:
            self._renderer.close()
        super().close()

    # ----------------------------------------------------------------------------- hooks

    def _reward(self, previous: float, distance: float, success: bool, violation: bool) -> float:
        """The step's reward: progress toward the goal, minus the time penalty, plus the
        success bonus, minus the violation penalty (the platform's Rewards)."""
        c = self.env_config
        reward = c.progress_weight * (previous - distance) - c.time_penalty
        if success:
            reward += c.success_bonus
        if violation:
            reward -= c.violation_penalty
        return float(reward)

    def _terminated(self, success: bool, violation: bool) -> bool:
        """Success, or a violation when ``terminate_on_violation``."""
        return bool(success or (violation and self.env_config.terminate_on_violation))

    def _info(self, violation: bool, sampled: bool, h_min: float, success: bool) -> dict[str, Any]:
        """The per-step info (the platform's Info table; each number of one numpy dtype at
        reset and every step, ``spec.InfoEntry``): ``violation`` of the step, ``sampled`` at
        the state; ``_state_info`` adds the platform's own entries."""
        world = self._world
        return {
            "cost": np.float32(1.0 if violation else 0.0),
            "sample_cost": np.float32(1.0 if sampled else 0.0),
            "min_barrier": np.float64(h_min),
            **self._state_info(),
            "is_success": bool(success),
            "distance_to_goal": np.float64(self._distance),
            "appear_skipped": np.int64(world.skipped),
            "not_viable_events": np.int64(world.not_viable),
            "uncertified": not world.certified,
            "uncertified_steps": np.int64(world.uncertified),
        }

    def _state_info(self) -> dict[str, Any]:
        """The platform's own info entries about the state (none by default)."""
        return {}

    def _check_steppable(self) -> None:
        """Raise unless ``step`` may run now (after ``reset``)."""
        if not self._reset_called:
            raise RuntimeError(f"{type(self).__name__}: call reset() before step()")

    # ------------------------------------------------------------------- platform builders

    @staticmethod
    def _split_config(
        config: Mapping[str, Any] | None, overrides: Mapping[str, Any]
    ) -> tuple[Any, Any, dict[str, Any]]:
        """``(env_config, scene_config, full mapping)`` from the user's keys."""
        raise NotImplementedError

    def _make_model(self) -> Any:
        """The plant model (a ``FlatSystem`` with ``step``, ``to_flat``, the input box)."""
        raise NotImplementedError

    def _make_observer(self) -> Any:
        """The observer: ``space`` and what ``_observation`` reads."""
        raise NotImplementedError

    @staticmethod
    def _generate_scene(rng: np.random.Generator, config: Any, model: Any, **kwargs: Any) -> Any:
        """The platform's scene generator (``generate_scene``'s signature)."""
        raise NotImplementedError

    @staticmethod
    def _check_start(scene: Any, model: Any, certificate: BackupPolicy) -> None:
        """Raise ``ValueError`` unless an episode can start on ``scene``."""
        raise NotImplementedError

    @staticmethod
    def _renderer_type() -> type:
        """The renderer class (imported on the first ``render``: matplotlib on demand)."""
        raise NotImplementedError

    # ------------------------------------------------------------------------ measurements

    def _input(self, a: Array) -> Array:
        """The input of a clipped action (no checks)."""
        raise NotImplementedError

    def _goal_distance(self) -> float:
        """Distance (m) from the plant's position to the goal."""
        raise NotImplementedError

    def _judge(self) -> tuple[float, bool, bool]:
        """``(h_min, violation, success)`` at the state."""
        raise NotImplementedError

    def _observation(self) -> NDArray[np.float32]:
        """The observation (the platform's table)."""
        raise NotImplementedError

    # --------------------------------------------------------------------------- internals

    def _start(self, scene: SceneT) -> None:
        """Begin an episode on ``scene`` (time 0, no barrier appeared, counters cleared)."""
        self._x = scene.x0.copy()  # type: ignore[attr-defined]
        self._steps = 0
        self._handoff: InputHandoff | None = None  # the last step's (None: unshielded)
        c = self.env_config
        self._world = self._episode_type(
            scene, dt=self.dt, guard=c.appear_guard, max_delay=c.appear_max_delay
        )
        self._prev_action = np.zeros(self.model.input_dim)
        self._trail = [self._x[: self._position_dim].copy()]
        self._distance = self._goal_distance()
        self.render_overlay = {"polytope": None, "plan": None}

    def _episode(self) -> BarrierTimeline:
        """The episode's barriers; before the first reset a placeholder (the fixed scene, else
        one from ``default_rng(0)``): ``isinstance(env, ShieldableEnv)`` reads every attribute."""
        if self._world is None:
            scene = self._fixed_scene
            self._start(self._draw_scene(np.random.default_rng(0)) if scene is None else scene)
        return self._world

    def _draw_scene(self, rng: np.random.Generator) -> SceneT:
        """A random scene drawn from ``rng``, its start certified by the certificate in use."""
        return self._generate_scene(
            rng, self.scene_config, self.model, dt=self.dt, backup=self._certificate
        )
