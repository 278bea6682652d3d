"""A state with no safe set is a failed step; any other exception under the safe set is a bug
that surfaces.

The FMPC filters turn ``NoSafeSetError`` (``fmpc_shield.errors``), and only it, into a failed
step that falls back (``FilterStatus``). Truth: a bug planted under the safe-set code (the
contact solver or the keep-in rows raising an exception of their own) propagates out of
``FMPCCBF.filter`` and ``Shield.step`` unchanged, where a ``ValueError`` used to become a
fallback step; a keep-out barrier whose gradient vanishes at the state (no separating row
exists) still gives the fallback with the safe set's message as the solver status.
"""

import numpy as np
import pytest

import fmpc_shield.safe_set.approximation as approximation
from fmpc_shield.barriers import Circle, KeepInEllipse, KeepOut
from fmpc_shield.filters.fmpc import FMPCCBF, FMPCCLFCBF
from fmpc_shield.filters.result import FilterStatus
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.shield import Shield

MODEL = Ackermann()
DT = 0.05
X = np.array([0.0, 0.0, 0.0, 5.0])
U_NOMINAL = np.array([0.0, 0.0])
OBSTACLE = Circle((20.0, 0.0), 3.0)
ARENA = KeepInEllipse((10.0, 0.0), (40.0, 30.0))
GOAL = np.array([40.0, 0.0, 0.0, 0.0])  # a flat goal beyond the obstacle (FMPC-CLF-CBF)
FILTERS = pytest.mark.parametrize(
    "make", [FMPCCBF, lambda model: FMPCCLFCBF(model, GOAL)], ids=["cbf", "clf_cbf"]
)


class BugUnderTheSafeSet(ValueError):
    """What a bug raises: a ``ValueError`` of its own (a numpy shape mismatch would), which a
    blanket ``except ValueError`` would mistake for a state without a safe set."""


def _broken(exc: BaseException):
    def solver(*args, **kwargs):
        raise exc

    return solver


def _break_the_contacts(monkeypatch, exc: BaseException) -> None:
    """Plant ``exc`` in both ways to the keep-outs' contacts: the stages one by one
    (``keep_out_contacts``) and the quadratic keep-outs' one compiled call (``quadratic_rows``)."""
    for name in ("keep_out_contacts", "quadratic_rows"):
        monkeypatch.setattr(approximation, name, _broken(exc))


#: A keep-out whose gradient vanishes everywhere: no tangent row can separate any state from it.
FLAT = KeepOut(lambda z: 1.0, lambda z: np.zeros(4), lambda z: np.zeros((4, 4)), name="flat")


@FILTERS
@pytest.mark.parametrize(
    "exc", [BugUnderTheSafeSet("operands could not be broadcast"), ZeroDivisionError("bug")]
)
def test_a_bug_in_the_contact_solver_propagates_out_of_the_filter(monkeypatch, make, exc):
    f = make(MODEL)
    assert f.filter(X, U_NOMINAL, [OBSTACLE]).status is FilterStatus.OPTIMAL
    _break_the_contacts(monkeypatch, exc)
    with pytest.raises(type(exc), match=str(exc)):
        f.filter(X, U_NOMINAL, [OBSTACLE])


@FILTERS
def test_a_bug_in_the_keep_in_rows_propagates_out_of_the_filter(monkeypatch, make):
    f = make(MODEL)
    monkeypatch.setattr(approximation, "keep_in_rows", _broken(BugUnderTheSafeSet("rows")))
    with pytest.raises(BugUnderTheSafeSet, match="rows"):
        f.filter(X, U_NOMINAL, [OBSTACLE, ARENA])


def test_a_bug_under_the_safe_set_propagates_out_of_the_shield(monkeypatch):
    shield = Shield(MODEL, DT)
    shield.step(X, U_NOMINAL, [OBSTACLE, ARENA])
    _break_the_contacts(monkeypatch, BugUnderTheSafeSet("bug"))
    with pytest.raises(BugUnderTheSafeSet, match="bug"):
        shield.step(X, U_NOMINAL, [OBSTACLE, ARENA])


@FILTERS
def test_a_state_with_no_safe_set_is_a_failed_step_with_the_fallback(make):
    """After a solved step the plan's tail is flown (the backup maneuver after it), and the
    solver status carries the safe set's reason."""
    f = make(MODEL)
    solved = f.filter(X, U_NOMINAL, [OBSTACLE])
    assert solved.status is FilterStatus.OPTIMAL
    failed = f.filter(X, U_NOMINAL, [OBSTACLE, FLAT])
    assert failed.status is FilterStatus.BACKUP_PLAN_TAIL
    assert failed.solver_status.startswith("error: safe set: barriers[1]: grad h is 0.0 at z")
    assert MODEL.clip_input(failed.u) == pytest.approx(failed.u)
    assert np.isnan(failed.xi) and np.isnan(failed.objective)
