"""Hold, then circle: the car's default backup family, and the committed trajectories it
certifies (its compiled kernels: ``hold_kernels``).

**Options.** With a curvature held the car's path is an arc of exactly that curvature, whatever
its speed does (``circles`` module docstring). Besides the two tightest rings from the state
(options 0 and 1, ``BackupCircles``'s), each hold time ``T`` of ``hold_times`` gives four
options: hold ``kappa_min``, ``0`` or ``kappa_max`` for ``n = round(T / dt)`` steps at the fixed
speed command that keeps the current speed (``s_c = -(a_s / b_s) s``, clipped into the box),
then fly the tightest ring from the state where the hold ends, for ever: (``kappa_min`` then
left), (``0`` then left), (``0`` then right), (``kappa_max`` then right); the two others are
options 0 and 1. An option is certified when its hold arc (``arcs``, ``polygon_arcs``,
against what each barrier occupies during the hold's time interval) and its ring (against
every barrier's envelope, ``ring_kernels.ring_one``) both keep the margin; its clearance is the
lesser of the two. Both are flown exactly: the hold is ``n`` held steps (``expand``), the ring
is the ``command`` of option 0 or 1 held for ever.

**Committed trajectories.** ``rollout`` integrates held inputs with the plant's exact step (the
same operations as ``Ackermann.step``), ``step_clearance`` checks each held step as the arc it
is during its own time interval, and ``switch_clearance`` the options from any state and time:
what the gatekeeper's committed trajectories need (``TrajectoryCertificate``). ``search`` is
``committed.search`` for this family in one compiled call (``SearchingCertificate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array, nonnegative_float, positive_float
from fmpc_shield.barriers import Barrier
from fmpc_shield.barriers.checks import barrier_tuple
from fmpc_shield.certificates.backup import (
    BackupPolicy,
    check_option,
    default_backup,
    named_backup,
)
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.certificates.committed import Commitment, CommittedTrajectory
from fmpc_shield.certificates.committed import search as protocol_search
from fmpc_shield.certificates.hold_kernels import (
    committed_search,
    option_clearances,
    rollout,
    step_clearances,
)
from fmpc_shield.certificates.planar_scene import compile_planar, refuse_ellipse
from fmpc_shield.certificates.ring_kernels import ellipse_consts
from fmpc_shield.errors import ArgumentTypeError, InvalidArgumentError
from fmpc_shield.models.ackermann import Ackermann

__all__ = ["DEFAULT_HOLD_TIMES", "BackupArcs", "CarScene"]

Array = NDArray[np.float64]

#: Hold times (s) of the default family: 1.5 to 42 m of arc at 3 to 12 m/s.
DEFAULT_HOLD_TIMES = (0.5, 1.0, 2.0, 3.5)


@dataclass(frozen=True, eq=False)
class CarScene:
    """A scene compiled by ``BackupArcs.compile``: the kernels' arrays (circles, capsules,
    ellipses, their constants, barriers in time, the polygons' vertex and polygon rows)."""

    arrays: tuple[Array, ...]


@dataclass(frozen=True)
class BackupArcs:
    """The car's hold-then-circle backups (module docstring): options 0 and 1 the tightest
    left and right rings, then four per hold time.

    Supports the barriers of ``BackupCircles`` (convex polygons included) and the barriers
    in time of ``fmpc_shield.barriers.timed`` (a moving polygon by what it occupies during
    each arc's interval). ``clearance``, ``certify`` take one state or a batch.

    Attributes:
        model: the car.
        dt: the control period (s) the holds are counted in (a ``PeriodicBackupPolicy``).
        margin: clearance (m) every option keeps from every barrier, ``>= 0``.
        hold_times: the hold times (s), each ``> 0`` (``n = max(1, round(T / dt))`` steps).
        num_options: ``2 + 4 len(hold_times)``.
    """

    model: Ackermann
    dt: float
    margin: float = 0.2
    hold_times: tuple[float, ...] = DEFAULT_HOLD_TIMES
    num_options: int = field(init=False)
    _hold_steps: NDArray[np.int64] = field(init=False, repr=False, compare=False)
    _curvature: Array = field(init=False, repr=False, compare=False)
    _speed: Array = field(init=False, repr=False, compare=False)
    _compiled_search: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.model, Ackermann):
            raise ArgumentTypeError(
                f"BackupArcs: model must be an Ackermann car, got {type(self.model).__name__}"
            )
        dt = positive_float(self.dt, "BackupArcs: dt")
        object.__setattr__(self, "dt", dt)
        object.__setattr__(self, "margin", nonnegative_float(self.margin, "BackupArcs: margin"))
        k_lo, k_hi = self.model.curvature_range
        if not k_lo < 0.0 < k_hi:
            raise InvalidArgumentError(
                "BackupArcs: the model's curvature range must hold 0 strictly inside (a left "
                f"and a right ring, and straight holds), got {self.model.curvature_range}"
            )
        times = tuple(positive_float(t, "BackupArcs: hold_times entry") for t in self.hold_times)
        object.__setattr__(self, "hold_times", times)
        steps = np.array([max(1, round(t / dt)) for t in times], dtype=np.int64)
        object.__setattr__(self, "_hold_steps", steps)
        object.__setattr__(self, "num_options", 2 + 4 * len(times))
        object.__setattr__(self, "_curvature", np.array([k_lo, k_hi]))
        object.__setattr__(self, "_speed", np.array(self.model.speed_range))
        # the compiled search flies this class's own methods: a subclass that overrides one of
        # them gets the protocol's search, which calls its overrides
        own = all(getattr(type(self), m) is getattr(BackupArcs, m) for m in _SEARCHED)
        object.__setattr__(self, "_compiled_search", own)

    @property
    def hold_steps(self) -> tuple[int, ...]:
        """Steps of each hold time."""
        return tuple(int(n) for n in self._hold_steps)

    def describe(self, option: int) -> tuple[float, int, float]:
        """``(hold curvature, hold steps, ring curvature)`` of ``option`` (0 steps: a ring)."""
        o = check_option(option, self.num_options)
        k_lo, k_hi = self.model.curvature_range
        if o < 2:
            return (k_hi if o == 0 else k_lo), 0, (k_hi if o == 0 else k_lo)
        h, c = divmod(o - 2, 4)
        hold, ring = ((k_lo, k_hi), (0.0, k_hi), (0.0, k_lo), (k_hi, k_lo))[c]
        return hold, int(self._hold_steps[h]), ring

    def compile(self, barriers: Sequence[Barrier]) -> CarScene:
        """The barriers compiled once for the calls of one step (``TrajectoryCertificate``)."""
        return CarScene(self._scene(barriers))

    def _scene(self, barriers: Sequence[Barrier] | CarScene) -> tuple[Array, ...]:
        if isinstance(barriers, CarScene):
            return barriers.arrays
        parts = compile_planar(
            barrier_tuple(barriers, allow_timed=True), self.model.flat_dim, "BackupArcs"
        )
        circles, capsules, ellipses, timed = parts.arrays()
        consts, bad = ellipse_consts(ellipses)
        if bad >= 0:
            refuse_ellipse(parts, bad)
        return circles, capsules, ellipses, consts, timed, *parts.polygon_arrays()

    def switch_clearance(
        self, states: Array, times: Array, barriers: Sequence[Barrier], first: bool = False
    ) -> Array:
        """``TrajectoryCertificate.switch_clearance``; with ``first`` only the rows up to the
        first state with a certified option are returned."""
        X = np.ascontiguousarray(states, dtype=float).reshape(-1, 4)
        T = np.ascontiguousarray(times, dtype=float).reshape(-1)
        model = self.model
        out, rows = option_clearances(
            X, T, self.dt, self._hold_steps, model.a_s, model.b_s, self._speed,
            self._curvature, self.margin, *self._scene(barriers), first,
        )  # fmt: skip
        return out[:rows]

    def clearance(self, x: ArrayLike, barriers: Sequence[Barrier]) -> Array:
        """Signed clearance (m) of each option from now, shape ``(..., num_options)``; ``>= 0``
        is certified, ``+inf`` without barriers (bounds in the safe direction: ``arcs``)."""
        x = finite_array(x, "x", last_dim=4)
        X = x.reshape(-1, 4)
        out = self.switch_clearance(X, np.zeros(len(X)), barriers)
        return out.reshape(*x.shape[:-1], self.num_options)

    def certify(self, x: ArrayLike, barriers: Sequence[Barrier]) -> NDArray[np.bool_]:
        """``clearance(x, barriers) >= 0``."""
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x: ArrayLike, barriers: Sequence[Barrier]) -> int:
        """The option of largest clearance at the single state ``x`` (ties: the first)."""
        x = finite_array(x, "x", shape=(4,))
        return int(np.argmax(self.clearance(x, barriers)))

    def _hold_speed(self, x: Array) -> float:
        s_lo, s_hi = self.model.speed_range
        return min(max(-(self.model.a_s / self.model.b_s) * float(x[3]), s_lo), s_hi)

    def command(self, x: ArrayLike, option: int, u_hint: ArrayLike | None = None) -> Array:
        """The first input of ``option`` from ``x``: a ring's curvature at the speed of
        ``u_hint`` (``s_min`` without one), or the hold's input."""
        x = finite_array(x, "x", shape=(4,))
        hold, steps, _ = self.describe(option)
        if steps:
            return self.model.clip_input(np.array([self._hold_speed(x), hold]))
        speed = (
            self.model.speed_range[0]
            if u_hint is None
            else float(finite_array(u_hint, "u_hint", shape=(2,))[0])
        )
        return self.model.clip_input(np.array([speed, hold]))

    def expand(self, x: Array, option: int, dt: float) -> tuple[Array, int]:
        """The hold's inputs ``(n, 2)`` and the ring option (0 or 1) flown after them."""
        hold, steps, ring = self.describe(option)
        u = np.array([self._hold_speed(x), hold])
        tail = 0 if ring == self.model.curvature_range[1] else 1
        return np.tile(u, (steps, 1)), tail

    def rollout(self, x: Array, inputs: Array, dt: float) -> Array:
        """``TrajectoryCertificate.rollout``: ``Ackermann.step``'s operations, compiled."""
        U = np.ascontiguousarray(inputs, dtype=float).reshape(-1, 2)
        return rollout(np.asarray(x, dtype=float), U, dt, self.model.a_s, self.model.b_s)

    def step_clearance(
        self, states: Array, inputs: Array, dt: float, barriers: Sequence[Barrier], t0: float
    ) -> Array:
        """``TrajectoryCertificate.step_clearance``: each step's exact arc (``arcs``)."""
        X = np.ascontiguousarray(states, dtype=float)
        U = np.ascontiguousarray(inputs, dtype=float).reshape(-1, 2)
        m = self.model
        scene = self._scene(barriers)
        return step_clearances(X, U, dt, t0, m.a_s, m.b_s, self.margin, *scene, False)

    def search(
        self,
        x: Array,
        inputs: Array,
        dt: float,
        barriers: Sequence[Barrier] | CarScene,
        max_tries: int,
    ) -> Commitment:
        """``committed.search(self, x, inputs, dt, barriers, max_tries)`` in one compiled call
        (``hold_kernels.committed_search``: the same kernels in the same order, the same result).
        A subclass that overrides a method the protocol's search calls (``_SEARCHED``) gets the
        protocol's search, with its overrides."""
        if not self._compiled_search:
            return protocol_search(self, x, inputs, dt, barriers, max_tries)
        m, U = self.model, np.ascontiguousarray(inputs, dtype=float).reshape(-1, 2)
        K, j, option, tail, least, states, held = committed_search(
            np.asarray(x, dtype=float), U, dt, max_tries, self._hold_steps, m.a_s, m.b_s,
            self._speed, self._curvature, self.margin, *self._scene(barriers),
        )  # fmt: skip
        if j < 0:
            return Commitment(None, K)
        return Commitment(CommittedTrajectory(states, held, tail, j, option, least), K)

    def step_deviation(self, dt: float) -> float:
        """0: a gatekeeper checks each held step as the arc it is (``step_clearance``), so no
        path strays from what was certified."""
        positive_float(dt, "dt")
        return 0.0


#: The methods ``committed.search`` calls; ``BackupArcs.search`` compiles them all.
_SEARCHED = ("compile", "rollout", "step_clearance", "switch_clearance", "expand", "_scene")


@default_backup.register(Ackermann)
def _(model: Ackermann, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    return BackupArcs(model, dt=dt, margin=margin)


#: The car's named backup families (``named_backup``).
CAR_BACKUPS = ("arcs", "circles")


@named_backup.register(Ackermann)
def _(model: Ackermann, name: str, *, dt: float, margin: float = 0.2) -> BackupPolicy:
    if name == "arcs":
        return BackupArcs(model, dt=dt, margin=margin)
    if name == "circles":  # the two rings of the one-step gate: the ablation
        return BackupCircles(model, margin=margin)
    raise InvalidArgumentError(f"backup={name!r} names no car backup family: one of {CAR_BACKUPS}")
