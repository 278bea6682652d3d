"""``QuadrotorBarrierEnv``: a quadrotor among spheres and ellipsoids, as a Gymnasium env.

The quadrotor (``fmpc_shield.models.quadrotor.Quadrotor``: thrust and two body rates as inputs, its
heading held) flies in a keep-in box among keep-out spheres and rotated ellipsoids, optionally
with spheres that shuttle along segments and barriers that appear during the episode, and must
reach a goal ball. The plant is the rigid body with its jerk-tracking inner loop,
``Quadrotor.step`` (integrated through the flat maps, ``docs/design/quadrotor.md`` section 4),
the same that the shield's gatekeeper predicts with. The environment does nothing to keep the
quadrotor safe: ``fmpc_shield.wrappers.FMPCShield`` does (its certificate: braking to hover,
``fmpc_shield.certificates.hover_braking``), through the ``fmpc_shield.interface.ShieldableEnv``
attributes this class implements; once attached, each step applies the input the shield certified,
bit for bit (``fmpc_shield.interface.InputSlot``).

## Action space

``Box(-1, 1, (3,), float32)``, mapped onto the (symmetric) input box, ``u = a * input_upper``
(``action_to_input``; an action outside ``[-1, 1]`` is clipped first):

| index | action             | input              | -1 maps to | +1 maps to |
|-------|--------------------|--------------------|------------|------------|
| 0     | thrust rate        | ``tau`` (m/s^3)    | -30        | 30         |
| 1     | body rate about x  | ``wx`` (rad/s)     | -3         | 3          |
| 2     | body rate about y  | ``wy`` (rad/s)     | -3         | 3          |

## Observation space

``Box(float32)`` of size ``13 + n_rays`` (``15 + 2 n_rays`` with ``observe_certificate``);
every entry is clipped into its bounds:

| index          | observation                                                       | range   |
|----------------|-------------------------------------------------------------------|---------|
| 0, 1, 2        | goal minus position, clipped to ``goal_scale`` m, over it         | [-1, 1] |
| 3, 4, 5        | velocity / ``speed_scale``                                        | [-1, 1] |
| 6, 7, 8        | the thrust axis ``b3`` (world frame; ``(0, 0, 1)`` when level)    | [-1, 1] |
| 9              | thrust ``c / c_max``                                              | [0, 1]  |
| 10, 11, 12     | previous applied action (zeros after reset)                       | [-1, 1] |
| 13 .. 13+n-1   | range along ray ``k`` / ``ray_range`` (``ray_directions``)        | [0, 1]  |

With ``observe_certificate=True`` (off by default: the table above, unchanged) the
observation goes on with the view of what blocks the quadrotor
(``fmpc_shield.envs.quadrotor.observation``):

| index            | observation                                                     | range   |
|------------------|-----------------------------------------------------------------|---------|
| 13+n             | clearance (m) of the certificate's best option at the state /   | [-1, 1] |
|                  | ``ray_range`` (``max`` of ``certificate.clearance`` against     |         |
|                  | ``certification_barriers``; < 0: uncertified)                   |         |
| 14+n             | the committed trajectory's clearance (m, when committed) /      | [-1, 1] |
|                  | ``ray_range`` on a shielded step that has one                   |         |
|                  | (``InputHandoff.committed_clearance``), else entry ``13+n``     |         |
| 15+n .. 15+2n-1  | range along ray ``k`` / ``ray_range`` (the same rays) with each | [0, 1]  |
|                  | moving sphere filling the capsule it sweeps                     |         |

The rays, a world-frame Fibonacci lattice, are exact (``fmpc_shield.envs.rays``) against the
current barriers (moving ones where they are now, or the capsules they sweep; the arena's
faces): ``1`` means nothing within ``ray_range``, ``0`` that the quadrotor is inside a barrier
(or a sweep).

## Rewards

Per step: ``progress_weight * (d_prev - d)`` (the decrease of the distance to the goal, in m),
minus ``time_penalty``, plus ``success_bonus`` on reaching the goal, minus
``violation_penalty`` on a violating step (``info["cost"] = 1``). Hooks: ``_reward``.

## Episode end

* Terminated (``_terminated``): within ``goal_radius`` of the goal (success); a violation
  (``info["cost"] = 1``) with ``terminate_on_violation``; or, always, the state out of the
  flight envelope (``info["out_of_envelope"]``: thrust outside ``thrust_range``, tilt above
  ``tilt_max``; the model is singular at zero thrust): ``step`` raises until ``reset``.
* Truncated: never by the environment itself; ``gymnasium.make`` adds a ``TimeLimit`` of the
  registered ``max_episode_steps`` (``fmpc_shield.registration.MAX_EPISODE_STEPS``).

## Info

| key                   | meaning                                                           |
|-----------------------|-------------------------------------------------------------------|
| ``cost``              | 1.0 on a violating step: its path entered a barrier (deeper than  |
|                       | 1 mm surely, ``quadrotor.path``) or ``sample_cost``, else 0.0     |
| ``sample_cost``       | 1.0 on a step whose state violates a barrier or the envelope      |
| ``min_barrier``       | smallest ``h`` over the current barriers at the state; < 0 means  |
|                       | violated (each ``h`` in its own units, e.g. m^2 for a sphere)     |
| ``out_of_envelope``   | the state's thrust or tilt is outside the model's limits          |
| ``is_success``        | the quadrotor is within ``goal_radius`` of the goal               |
| ``distance_to_goal``  | distance (m) from the quadrotor to the goal                       |
| ``appear_skipped``    | appear events dropped so far (not admissible within their delay)  |
| ``not_viable_events`` | barrier changes that left a certified state with no certified     |
|                       | backup (only possible with ``appear_guard=False``)                |
| ``uncertified``       | the certificate in use does not certify the state after it        |
| ``uncertified_steps`` | steps this episode that ended uncertified, whatever came before   |

Nothing in ``info`` depends on wall time.

## Scenes, moving and appearing barriers; rendering

Each reset draws a scene from ``self.np_random`` (``generate_quadrotor_scene``, its start
certified by the certificate in use), runs the scene of the layout file ``scene_file``
(``docs/layouts.md``; a path or a shipped layout, ``fmpc_shield.scenarios.LAYOUTS``) or takes
``options["scene"]``, a ``QuadrotorScene``, each checked by ``check_quadrotor_start`` (a
layout's at construction too). Moving spheres are certified by the capsules they sweep;
appearing barriers are guarded (``fmpc_shield.envs.quadrotor.events``) until
``appear_guard=False``. The certificate is the env's own braking to hover (margin ``margin``)
until a shield's ``attach(certificate)``. ``render()`` draws two orthographic views, x-y and
x-z, with the shield's ``render_overlay`` (``fmpc_shield.envs.quadrotor.rendering``): a
``(render_size, render_size, 3)`` uint8 frame (``"rgb_array"``) or one pyplot window
(``"human"``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.envs.barrier_env import BarrierEnv
from fmpc_shield.envs.config import layout_for
from fmpc_shield.envs.quadrotor.config import default_config as _default_config
from fmpc_shield.envs.quadrotor.config import split_config
from fmpc_shield.envs.quadrotor.events import QuadrotorEpisodeBarriers
from fmpc_shield.envs.quadrotor.observation import QuadrotorObserver
from fmpc_shield.envs.quadrotor.path import FlightPath
from fmpc_shield.envs.quadrotor.scenes import (
    QuadrotorScene,
    check_quadrotor_start,
    flight_envelope,
    generate_quadrotor_scene,
)
from fmpc_shield.models.quadrotor import Quadrotor

if TYPE_CHECKING:
    from fmpc_shield.envs.quadrotor.rendering import QuadrotorFrame  # matplotlib only to draw

__all__ = ["QuadrotorBarrierEnv"]

Array = NDArray[np.float64]


class QuadrotorBarrierEnv(BarrierEnv[QuadrotorScene]):
    """The quadrotor among barriers (see the module docstring for spaces, rewards, info).

    The episode loop, the ``ShieldableEnv`` attributes and the hooks ``_reward`` and ``_info``
    are ``fmpc_shield.envs.barrier_env.BarrierEnv``'s; this class supplies the quadrotor, its
    action map, its observation and drawing, and the flight envelope (``_judge`` records
    leaving it, ``_terminated`` ends the episode on it, ``step`` refuses to go on after it).

    Args:
        config: overrides of ``default_config()`` (unknown keys raise ``ValueError``).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        **overrides: more overrides, applied after ``config``.

    Attributes:
        model: the quadrotor, ``Quadrotor()``.
        dt: control period (s); each input is held for ``dt`` (``model.step``).
        config: the full configuration in use (every key of ``default_config()``).
        env_config: the ``QuadrotorEnvConfig`` built from the environment keys of ``config``.
        scene_config: the ``QuadrotorSceneConfig`` built from its scene keys.
        render_overlay: what the shield asks the renderer to draw (polytope, plan).
    """

    _scene_type = QuadrotorScene
    _episode_type = QuadrotorEpisodeBarriers
    _path_type = FlightPath
    _position_dim = 3
    _split_config = staticmethod(split_config)
    _generate_scene = staticmethod(generate_quadrotor_scene)
    _check_start = staticmethod(check_quadrotor_start)

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The default configuration: every field of ``QuadrotorEnvConfig``, then of
        ``QuadrotorSceneConfig`` (``fmpc_shield.envs.quadrotor.config``); a fresh dict."""
        return _default_config()

    def __init__(
        self,
        config: Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self._lost = False  # the state left the flight envelope (set by _judge)
        super().__init__(config, render_mode, **overrides)
        self._input_hi = self.model.input_upper
        layout = layout_for(self.env_config.scene_file, "quadrotor", "QuadrotorBarrierEnv")
        if layout is not None:  # every episode runs it (a start of 3 numbers: hover there)
            self._fixed_scene = QuadrotorScene(
                layout.arena, layout.static, layout.moving, layout.start, layout.goal
            )
            check_quadrotor_start(self._fixed_scene, self.model, self._certificate)

    @property
    def state(self) -> Array:
        """The state ``[p, v, alpha, beta, c]`` (a copy)."""
        return super().state

    def action_to_input(self, action: ArrayLike) -> Array:
        """``u = clip(a, -1, 1) * input_upper``, over leading axes."""
        return self._input(np.clip(finite_array(action, "action", last_dim=3), -1.0, 1.0))

    def input_to_action(self, u: ArrayLike) -> Array:
        """``a = u / input_upper`` (the inverse of ``action_to_input`` on the box; an input
        outside the box maps outside ``[-1, 1]``, unclipped)."""
        return finite_array(u, "u", last_dim=3) / self._input_hi

    def action_to_input_unchecked(self, action: Array) -> Array:
        """``action_to_input`` of one float64 action, finite and inside ``[-1, 1]``, without
        its check and clip (``fmpc_shield.interface.UncheckedActionMaps``: the shield's)."""
        return self._input(action)

    def input_to_action_unchecked(self, u: Array) -> Array:
        """``input_to_action`` of one float64 input inside the box, without its check."""
        return u / self._input_hi

    def frame(self) -> QuadrotorFrame:
        """What a rendered picture shows now (``quadrotor.rendering.draw_views`` draws it)."""
        from fmpc_shield.envs.quadrotor.rendering import QuadrotorFrame

        fields = self._frame_fields()
        return QuadrotorFrame(
            **fields,
            flat_state=self.model.to_flat(self._x),
            trail=np.asarray(self._trail).reshape(-1, 3),
            ray_directions=self._observer.directions,
            ray_ranges=self._observer.rays(self._x, self._world.barriers),
        )

    # ----------------------------------------------------------------------------- hooks

    def _terminated(self, success: bool, violation: bool) -> bool:
        """Success; a violation when ``terminate_on_violation``; leaving the flight envelope."""
        return super()._terminated(success, violation) or self._lost

    def _state_info(self) -> dict[str, Any]:
        """``out_of_envelope`` (module docstring table)."""
        return {"out_of_envelope": bool(self._lost)}

    def _check_steppable(self) -> None:
        """After ``reset``, and not after the state left the flight envelope."""
        super()._check_steppable()
        if self._lost:
            raise RuntimeError(
                "QuadrotorBarrierEnv: the state left the flight envelope (the episode "
                "terminated); call reset()"
            )

    # ------------------------------------------------------------------- platform pieces

    def _make_model(self) -> Quadrotor:
        return Quadrotor()

    def _make_observer(self) -> QuadrotorObserver:
        settings = self.env_config
        return QuadrotorObserver(
            self.model, settings.n_rays, settings.ray_range, settings.speed_scale,
            settings.goal_scale, settings.observe_certificate,
        )  # fmt: skip

    @staticmethod
    def _renderer_type() -> type:
        from fmpc_shield.envs.quadrotor.rendering import QuadrotorRenderer  # matplotlib

        return QuadrotorRenderer

    def _observation(self) -> NDArray[np.float32]:
        """The observation (module docstring table)."""
        world = self._world
        return self._observer(
            self._x, world.scene.goal, world.barriers, self._prev_action,
            self._certificate, world.certification_barriers, self._handoff,
        )  # fmt: skip

    def _input(self, a: Array) -> Array:
        """The input of a clipped action: ``a * input_upper``."""
        return a * self._input_hi

    def _start(self, scene: QuadrotorScene) -> None:
        """Begin an episode on ``scene``, inside the flight envelope again."""
        self._lost = False
        super()._start(scene)

    def _goal_distance(self) -> float:
        return float(np.linalg.norm(self._world.scene.goal - self._x[:3]))

    def _judge(self) -> tuple[float, bool, bool]:
        """``(h_min, violation, success)`` at the state: the smallest barrier value, whether it
        or the flight envelope is violated (``_lost`` records the latter), whether the
        quadrotor is within ``goal_radius`` of the goal."""
        z = self.model.to_flat(self._x)
        h_min = min(float(b.h(z)) for b in self._world.barriers)
        self._lost = not flight_envelope(self.model, self._x)
        violation = h_min < 0.0 or self._lost
        return h_min, violation, self._distance <= self.scene_config.goal_radius
