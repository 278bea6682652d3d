"""``AckermannBarrierEnv``: the paper's Ackermann car (eq. 13) among barriers, as a Gymnasium env.

The car drives in a keep-in ellipse among keep-out circles and ellipses (eq. 8, 17) (and
convex polygons: ``polygon_fraction``; a layout's keep-in polygon, ``scene_file``), optionally
with obstacles that shuttle along segments and barriers that appear during the episode, and must
reach a goal disc. It cannot stop (speed box ``[3, 12]`` m/s) and turns no tighter than 10 m.
The environment itself does nothing to keep the car safe: ``fmpc_shield.wrappers.FMPCShield``
does, through the ``fmpc_shield.interface.ShieldableEnv`` attributes this class implements
(``model``, ``dt``, ``state``, ``barriers``, ``certification_barriers``, ``action_to_input``,
``input_to_action``, ``attach``, ``hand_over``): once attached, each step applies the input the
shield certified, bit for bit (``fmpc_shield.interface.InputSlot``).

## Action space

``Box(-1, 1, (2,), float32)``, mapped affinely onto the input box (``action_to_input``; an
action outside ``[-1, 1]`` is clipped first):

| index | action             | input                 | -1 maps to | +1 maps to |
|-------|--------------------|-----------------------|------------|------------|
| 0     | speed command      | ``s_c`` (m/s)         | 3          | 12         |
| 1     | curvature command  | ``kappa_c`` (1/m)     | -0.1       | 0.1        |

## Observation space

``Box(float32)`` of size ``8 + n_rays`` (``10 + 2 n_rays`` with ``observe_certificate``);
every entry is clipped into its bounds:

| index        | observation                                                  | range    |
|--------------|--------------------------------------------------------------|----------|
| 0            | speed ``s / s_max``                                          | [0, 1]   |
| 1, 2         | ``sin(theta)``, ``cos(theta)`` of the heading                | [-1, 1]  |
| 3            | distance to the goal / arena diameter (``2 max(semi-axes)``; | [0, 1]   |
|              | a keep-in polygon's: its widest pair of vertices)            |          |
| 4, 5         | sin, cos of the goal's bearing in the car frame (0 = ahead)  | [-1, 1]  |
| 6, 7         | previous applied action (zeros after reset)                  | [-1, 1]  |
| 8 .. 8+n-1   | range along ray ``k`` / ``ray_range``, ray ``k`` at angle    | [0, 1]   |
|              | ``2 pi k / n_rays`` from the heading (counter-clockwise)     |          |

With ``observe_certificate=True`` (off by default: the table above, unchanged) the
observation goes on with the view of what blocks the car
(``fmpc_shield.envs.car.observation``):

| index            | observation                                                | range    |
|------------------|------------------------------------------------------------|----------|
| 8+n              | clearance (m) of the certificate's best option at the      | [-1, 1]  |
|                  | state / ``ray_range`` (``max`` of ``clearance`` against    |          |
|                  | ``certification_barriers``; < 0: uncertified)              |          |
| 9+n              | the committed trajectory's clearance (m, when committed) / | [-1, 1]  |
|                  | ``ray_range`` on a shielded step that has one              |          |
|                  | (``InputHandoff.committed_clearance``), else entry ``8+n`` |          |
| 10+n .. 10+2n-1  | range along ray ``k`` / ``ray_range`` (the same rays) with | [0, 1]   |
|                  | each moving obstacle filling the capsule it sweeps         |          |

Ray ranges are exact (closed-form ray-quadric, ray-capsule and ray-polygon intersection,
``fmpc_shield.envs.rays.ray_distances``) against the current barriers: keep-out circles,
ellipses and polygons (moving ones where they are now, or the regions they sweep) and the
arena wall;
``1`` means nothing within ``ray_range``, ``0`` that the car is inside a barrier (or a sweep).

## Rewards

Per step: ``progress_weight * (d_prev - d)`` (the decrease of the distance to the goal, in m),
minus ``time_penalty``, plus ``success_bonus`` on reaching the goal, minus
``violation_penalty`` on a step whose path entered a barrier (``info["cost"] = 1``). Hooks:
``_reward``.

## Episode end

* Terminated (``_terminated``): the car is within ``goal_radius`` of the goal (success), or the
  step's path entered a barrier (``info["cost"] = 1``) and ``terminate_on_violation`` is set.
* Truncated: never by the environment itself. ``gymnasium.make`` adds a ``TimeLimit`` of the
  registered ``max_episode_steps`` (``fmpc_shield.registration.MAX_EPISODE_STEPS = 500``, 25 s
  at ``dt = 0.05``; ``gymnasium.make(id, max_episode_steps=N)`` changes it and
  ``env.spec.max_episode_steps`` tells it): one truncation mechanism. A directly constructed
  ``AckermannBarrierEnv`` has no episode limit; wrap it in
  ``gymnasium.wrappers.TimeLimit(env, MAX_EPISODE_STEPS)``.

## Info

| key                   | meaning                                                           |
|-----------------------|-------------------------------------------------------------------|
| ``cost``              | 1.0 on a step whose path entered a barrier, else 0.0: the arc     |
|                       | driven against the barriers during it (moving ones where they are |
|                       | at each instant; exact for static discs, else any entry deeper    |
|                       | than 1 mm, ``car.path``) or the state after it (``sample_cost``)  |
| ``sample_cost``       | 1.0 on a step whose state (the sample) violates a barrier         |
| ``min_barrier``       | smallest ``h`` over the current barriers at the state; < 0 means  |
|                       | violated (each ``h`` in its own units, e.g. m^2 for a circle)     |
| ``is_success``        | the car is within ``goal_radius`` of the goal                     |
| ``distance_to_goal``  | distance (m) from the car to the goal                             |
| ``appear_skipped``    | appear events dropped so far (not admissible within their delay)  |
| ``not_viable_events`` | barrier changes that left a certified state with no certified     |
|                       | backup circle (only possible with ``appear_guard=False``)         |
| ``uncertified``       | no backup option of the certificate in use is certified after it  |
| ``uncertified_steps`` | steps this episode that ended uncertified, whatever came before   |

Nothing in ``info`` depends on wall time.

## Scenes, moving and appearing barriers

``scenario="random"`` draws a scene at every reset from ``self.np_random`` (``generate_scene``,
its start certified by the certificate in use), ``"paper"`` runs the paper's scene,
``scene_file`` the scene of a layout file (``docs/layouts.md``; a path or a shipped layout,
``fmpc_shield.scenarios.LAYOUTS``: its arena may be a keep-in polygon, its barriers convex
polygons, boxes and unions of them), ``reset(options={"scene": scene})`` a given ``Scene``,
each checked by ``check_start`` (``ValueError`` naming the rule; a layout's at construction
too). Moving obstacles follow ``MovingBarrier.at``;
``certification_barriers`` holds each one as ``KnownMotion`` (its law from now: a committed
trajectory's pieces clear where it can be during their interval, the ring flown for ever its
whole sweep). Appearing barriers are guarded (``fmpc_shield.envs.events``: on a shielded step
with a committed trajectory, admitted when they clear the car by the margin and leave the
trajectory clear; otherwise when they leave a certified backup option and revoke none; else
retried for ``appear_max_delay`` s, then dropped), or fire on schedule with
``appear_guard=False``. The certificate is the env's own ``BackupArcs`` (margin ``margin``)
until a shield's ``attach(certificate)``.

## Rendering

``render_mode="rgb_array"``: ``render()`` returns a ``(render_size, render_size, 3)`` uint8
frame drawn with matplotlib's Agg canvas (no display; ``fmpc_shield.envs.car.rendering``).
``"human"``: the same drawing in one reused pyplot window, refreshed on every step. The shield
can set ``render_overlay = {"polytope": Polytope | None, "plan": (N+1, 2) | None}``: the
polytope's slice at the current velocity (``A_p p <= b - A_v v``) and the plan are drawn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, finite_floats
from fmpc_shield.envs.barrier_env import BarrierEnv
from fmpc_shield.envs.car.config import default_config, split_config
from fmpc_shield.envs.car.events import EpisodeBarriers
from fmpc_shield.envs.car.observation import Observer
from fmpc_shield.envs.car.path import StepArc
from fmpc_shield.envs.car.scenes import Scene, check_start, generate_scene, paper_scene
from fmpc_shield.envs.car.state_check import least_h
from fmpc_shield.envs.config import layout_for
from fmpc_shield.models.ackermann import Ackermann

if TYPE_CHECKING:
    from fmpc_shield.envs.car.rendering import Frame  # matplotlib only when drawing

__all__ = ["AckermannBarrierEnv"]

Array = NDArray[np.float64]


class AckermannBarrierEnv(BarrierEnv[Scene]):
    """The Ackermann car among barriers (see the module docstring for spaces, rewards, info).

    The episode loop, the ``ShieldableEnv`` attributes and the hooks ``_reward``,
    ``_terminated`` and ``_info`` are ``fmpc_shield.envs.barrier_env.BarrierEnv``'s; this class
    supplies the car, its affine action map, its observation and its drawing.

    Args:
        config: overrides of ``default_config()`` (unknown keys raise ``ValueError``).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        **overrides: more overrides, applied after ``config``.

    Attributes:
        model: the car, ``Ackermann()`` (eq. 13).
        dt: control period (s); each input is held for ``dt`` (``model.step``).
        config: the full configuration in use (every key of ``default_config()``).
        env_config: the ``EnvConfig`` built from the environment keys of ``config``.
        scene_config: the ``SceneConfig`` built from the scene keys of ``config``.
        render_overlay: what the shield asks the renderer to draw (polytope, plan).
    """

    _scene_type = Scene
    _episode_type = EpisodeBarriers
    _path_type = StepArc
    _position_dim = 2
    _split_config = staticmethod(split_config)
    _generate_scene = staticmethod(generate_scene)
    _check_start = staticmethod(check_start)

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The default configuration: every field of ``EnvConfig``, then of ``SceneConfig``
        (``fmpc_shield.envs.car.config``), with its default; a fresh dict each call."""
        return default_config()

    def __init__(
        self,
        config: Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__(config, render_mode, **overrides)
        if self.env_config.scenario == "paper":
            self._fixed_scene = paper_scene()
        layout = layout_for(self.env_config.scene_file, "car", "AckermannBarrierEnv")
        if layout is not None:  # every episode runs it: its start checked once here
            self._fixed_scene = Scene(
                layout.arena, layout.static, layout.moving, layout.start, layout.goal
            )
            check_start(self._fixed_scene, self.model, self._certificate)
        self._input_lo, self._input_hi = self.model.input_lower, self.model.input_upper
        # the box as floats, for the one-action fast path of the action maps
        self._box = (self._input_lo.tolist(), (self._input_hi - self._input_lo).tolist())

    @property
    def state(self) -> Array:
        """The car's state ``[px, py, theta, s]`` (a copy)."""
        return super().state

    def action_to_input(self, action: ArrayLike) -> Array:
        """``u = lower + (clip(a, -1, 1) + 1) / 2 * (upper - lower)``, over leading axes."""
        one = finite_floats(action, 2)
        if one is not None:  # one action: the same operations on floats (clip: no signed 0)
            return self._input_one(*(min(max(a, -1.0), 1.0) for a in one))
        return self._input(np.clip(finite_array(action, "action", last_dim=2), -1.0, 1.0))

    def input_to_action(self, u: ArrayLike) -> Array:
        """``a = 2 (u - lower) / (upper - lower) - 1`` (the inverse of ``action_to_input`` on
        the box; an input outside the box maps outside ``[-1, 1]``, unclipped)."""
        one = finite_floats(u, 2)
        if one is not None:
            return self._action_one(*one)
        u = finite_array(u, "u", last_dim=2)
        return 2.0 * (u - self._input_lo) / (self._input_hi - self._input_lo) - 1.0

    def action_to_input_unchecked(self, action: Array) -> Array:
        """``action_to_input`` of one float64 action, finite and inside ``[-1, 1]``, without
        its check and clip (``fmpc_shield.interface.UncheckedActionMaps``: the shield's)."""
        return self._input_one(*action.tolist())

    def input_to_action_unchecked(self, u: Array) -> Array:
        """``input_to_action`` of one float64 input inside the box, without its check."""
        return self._action_one(*u.tolist())

    def _input_one(self, a0: float, a1: float) -> Array:
        """The input of one clipped action, on floats (``_input``'s operations)."""
        (l0, l1), (w0, w1) = self._box
        return np.array([l0 + 0.5 * (a0 + 1.0) * w0, l1 + 0.5 * (a1 + 1.0) * w1])

    def _action_one(self, u0: float, u1: float) -> Array:
        """The action of one input, on floats (``input_to_action``'s operations)."""
        (l0, l1), (w0, w1) = self._box
        return np.array([2.0 * (u0 - l0) / w0 - 1.0, 2.0 * (u1 - l1) / w1 - 1.0])

    def frame(self) -> Frame:
        """What a rendered picture shows now (``fmpc_shield.envs.car.rendering.draw`` draws it)."""
        from fmpc_shield.envs.car.rendering import Frame

        fields = self._frame_fields()
        x = self._x
        angles = float(x[2]) + self._observer.offsets
        return Frame(
            **fields,
            trail=np.asarray(self._trail),
            ray_angles=angles,
            ray_ranges=self._observer.rays(x, angles, self._world.barriers),
            velocity=self.model.to_flat(x)[2:4],
        )

    # ------------------------------------------------------------------- platform pieces

    def _make_model(self) -> Ackermann:
        return Ackermann()

    def _make_observer(self) -> Observer:
        c = self.env_config
        return Observer(c.n_rays, c.ray_range, self.model.speed_range[1], c.observe_certificate)

    @staticmethod
    def _renderer_type() -> type:
        from fmpc_shield.envs.car.rendering import AckermannRenderer  # matplotlib on demand

        return AckermannRenderer

    def _observation(self) -> NDArray[np.float32]:
        """The observation (module docstring table)."""
        world = self._world
        return self._observer(
            self._x, world.scene, world.barriers, self._prev_action,
            self._certificate, world.certification_barriers, self._handoff,
        )  # fmt: skip

    def _input(self, a: Array) -> Array:
        """The input of a clipped action (no checks)."""
        return self._input_lo + 0.5 * (a + 1.0) * (self._input_hi - self._input_lo)

    def _goal_distance(self) -> float:
        d = self._world.scene.goal - self._x[:2]
        return math.sqrt(float(d.dot(d)))  # np.linalg.norm's sum, without its calls

    def _judge(self) -> tuple[float, bool, bool]:
        """``(h_min, violation, success)``: the smallest barrier value at the state, whether it
        is negative, whether the car is within ``goal_radius`` of the goal."""
        h_min = least_h(self.model.to_flat(self._x), self._world.barriers)
        return h_min, h_min < 0.0, self._distance <= self.scene_config.goal_radius
