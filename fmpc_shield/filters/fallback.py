"""What the FMPC filters apply when their QP is not solved, and the unsafe-state test.

In order (``FilterStatus``): the shifted tail of the last solved plan (``BACKUP_PLAN_TAIL``:
the ``j``-th call since that plan applies its ``v_j`` mapped at the current state and
clipped, ``j = 1..N-1``), then the model's backup maneuver (``BACKUP_MANEUVER``:
``backup.command(x, backup.best_option(x, barriers), u_hint=...)``, clipped). A state that
already violates a barrier gets the backup maneuver (``UNSAFE_STATE``; ``violates``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from fmpc_shield._validate import finite_array, positive_int
from fmpc_shield.barriers import Barrier, Box, ConvexPolygon, KeepInEllipse, QuadraticKeepOut
from fmpc_shield.barriers.dispatch import barrier_capability, resolve
from fmpc_shield.errors import ArgumentTypeError
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.safe_set.polyhedral_contacts import box_excess, polygon_excess
from fmpc_shield.safe_set.quadratic_contacts import quadratic_forms

if TYPE_CHECKING:
    from fmpc_shield.certificates.backup import BackupPolicy
    from fmpc_shield.models.flat import FlatSystem

__all__ = ["Fallback", "clear_test", "violates"]

Array = NDArray[np.float64]

#: ``violates`` settles a batched barrier as safe with one compiled evaluation when its test
#: value (``(p - c)^T E (p - c) - 1`` of a quadratic keep-out, ``1 - (p - c)^T E (p - c)`` of a
#: planar keep-in ellipse, the largest excess ``n_i . p - c_i`` of a polygon or a box) exceeds
#: this; closer ones are evaluated by their own ``h``.
_CLEAR_MARGIN = 1e-9

#: ``test(z, group)``: which barriers of a group of one kind are clearly safe at ``z``.
ClearTest = Callable[[Array, list[Barrier]], list[bool]]


def _quadratic_clear(z: Array, group: list[Barrier]) -> list[bool]:
    """Circles, ellipses, spheres, ellipsoids (``h = scale ((p - c)^T E (p - c) - 1)``,
    ``scale > 0``): safe when the quadratic form (``quadratic_forms``, per position dimension)
    is clearly above 1; planar keep-in ellipses (``h = 1 - (p - c)^T E (p - c)``), in the same
    call, when it is clearly below 1."""
    clear = [False] * len(group)
    dims: dict[int, list[int]] = {}
    for i, b in enumerate(group):
        dims.setdefault(b.center.shape[0], []).append(i)  # type: ignore[attr-defined]
    for rows in dims.values():
        centers = np.array([group[i].center for i in rows])  # type: ignore[attr-defined]
        form = quadratic_forms(z, centers, np.array([group[i].E for i in rows]))  # type: ignore[attr-defined]
        for i, f in zip(rows, form.tolist(), strict=True):
            clear[i] = (1.0 - f if group[i].keep_in else f - 1.0) > _CLEAR_MARGIN
    return clear


def _polygon_clear(z: Array, group: list[Barrier]) -> list[bool]:
    """Convex polygons: outside one edge's half-plane (excess ``> 0``) is outside, ``h > 0``."""
    starts = np.zeros(len(group) + 1, dtype=np.int64)
    starts[1:] = np.cumsum([b.offsets.shape[0] for b in group])  # type: ignore[attr-defined]
    normals = np.concatenate([b.normals for b in group])  # type: ignore[attr-defined]
    offsets = np.concatenate([b.offsets for b in group])  # type: ignore[attr-defined]
    return [e > _CLEAR_MARGIN for e in polygon_excess(z, normals, offsets, starts).tolist()]


def _box_clear(z: Array, group: list[Barrier]) -> list[bool]:
    """3-D boxes: outside one face's slab (excess ``> 0``) is outside, ``h > 0``."""
    centers, R, half = (np.array([getattr(b, f) for b in group])
                        for f in ("center", "rotation", "half"))  # fmt: skip
    return [e > _CLEAR_MARGIN for e in box_excess(z, centers, R, half).tolist()]


@barrier_capability("batched unsafe-state test")
def clear_test(barrier: Barrier) -> ClearTest | None:
    """The compiled test that settles ``barrier``'s kind as clearly safe in a batch, or None
    for a kind decided by its own ``h`` alone (``violates``)."""


@clear_test.register
def _(barrier: Barrier) -> ClearTest | None:
    return None


@clear_test.register
def _(barrier: QuadraticKeepOut) -> ClearTest | None:
    return _quadratic_clear


@clear_test.register
def _(barrier: KeepInEllipse) -> ClearTest | None:  # the arena, batched with the keep-outs
    return _quadratic_clear


@clear_test.register
def _(barrier: ConvexPolygon) -> ClearTest | None:
    return _polygon_clear


@clear_test.register
def _(barrier: Box) -> ClearTest | None:
    return _box_clear


def violates(z: Array, barriers: tuple[Barrier, ...]) -> bool:
    """``any(b.h(z) < 0 for b in barriers)``, with the keep-outs of a compiled test batched.

    Each kind with a ``clear_test`` (quadratic keep-outs with planar keep-in ellipses,
    polygons, boxes) is tested in one call per kind; a barrier its test finds clearly safe (by
    ``_CLEAR_MARGIN``) is safe, and the others, and every other barrier, are decided by their
    own ``h`` (so the answer is ``h``'s, exactly).
    """
    groups: dict[ClearTest, list[Barrier]] = {}
    undecided: list[Barrier] = []
    kinds: dict[type, ClearTest | None] = {}  # a scene has few kinds: one lookup per kind
    for b in barriers:
        cls = b.__class__
        test = kinds[cls] if cls in kinds else kinds.setdefault(cls, resolve(clear_test, cls)(b))
        if test is None:
            undecided.append(b)
        else:
            groups.setdefault(test, []).append(b)
    for test, group in groups.items():
        undecided += [b for b, clear in zip(group, test(z, group), strict=True) if not clear]
    return any(float(b.h(z)) < 0.0 for b in undecided)


class Fallback:
    """The plan tail, then the backup maneuver (see the module docstring).

    Per-episode state: the last solved plan and the calls since it (``tick`` once per call,
    ``store`` when a QP is solved, ``reset`` at the start of an episode).

    Args:
        model: the flat plant.
        backup: the backup policy; only ``best_option`` and ``command`` are used.
        horizon: ``N``: a plan has inputs for ``N - 1`` further calls.
    """

    def __init__(self, model: FlatSystem, backup: BackupPolicy, horizon: int) -> None:
        for method in ("best_option", "command"):  # the members the fallback uses
            if not callable(getattr(backup, method, None)):
                raise ArgumentTypeError(f"backup must have a callable {method}(), got {backup!r}")
        self.model = model
        self.backup = backup
        self.horizon = positive_int(horizon, "horizon")
        self.reset()

    def reset(self) -> None:
        """Forget the stored plan."""
        self._plan: Array | None = None
        self._age = 0

    def tick(self) -> None:
        """One more call since the stored plan."""
        if self._plan is not None:
            self._age += 1

    def store(self, v_plan: Array) -> None:
        """The plan of the QP solved this call."""
        self._plan, self._age = v_plan.copy(), 0

    def maneuver(self, x: Array, barriers: tuple[Barrier, ...], u_hint: Array | None) -> Array:
        """The backup maneuver's input at ``x``, clipped into the box."""
        option = self.backup.best_option(x, barriers)
        u = finite_array(self.backup.command(x, option, u_hint=u_hint), "backup command")
        return self.model.clip_input(u)

    def apply(
        self, x: Array, z: Array, barriers: tuple[Barrier, ...], u_hint: Array | None
    ) -> tuple[Array, FilterStatus]:
        """The input when this call's QP was not solved, and which fallback gave it."""
        if self._plan is not None and self._age < self.horizon:
            u = self.model.physical_input(z, self._plan[self._age])
            return self.model.clip_input(u), FilterStatus.BACKUP_PLAN_TAIL
        return self.maneuver(x, barriers, u_hint), FilterStatus.BACKUP_MANEUVER
