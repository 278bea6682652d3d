"""The package's exceptions (``fmpc_shield.errors``): the hierarchy, and that the entry points
raise its classes by name.

Truth: the builtins a caller caught before the hierarchy existed (``ValueError``,
``TypeError``, ``RuntimeError``) still catch every refusal, and each refusal is the class its
rule names: a bad argument ``InvalidArgumentError`` / ``ArgumentTypeError``, a state with no
safe set ``NoSafeSetError``, a broken hand-off to the plant ``ShieldBypassError``. The filters'
use of ``NoSafeSetError`` (a failed step, any other exception a bug that surfaces):
``tests/filters/test_no_safe_set.py``.
"""

import numpy as np
import pytest

from fmpc_shield import errors
from fmpc_shield.barriers import Circle, KeepInEllipse
from fmpc_shield.errors import (
    ArgumentTypeError,
    FMPCShieldError,
    InvalidArgumentError,
    NoSafeSetError,
    ShieldBypassError,
    SolverError,
    UnsupportedBarrierError,
)
from fmpc_shield.interface import InputHandoff, InputSlot, shield_step
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.qp.backends import backend_from
from fmpc_shield.safe_set.approximation import approximate_safe_set, contact_points

#: Each class and the builtin it also derives from.
BUILTINS = {
    InvalidArgumentError: ValueError,
    ArgumentTypeError: TypeError,
    UnsupportedBarrierError: TypeError,
    ShieldBypassError: TypeError,
    NoSafeSetError: ValueError,
    SolverError: RuntimeError,
}


# ---------------------------------------------------------------------------- hierarchy


def test_every_exported_name_exists_and_is_an_exception_of_the_package():
    assert sorted(errors.__all__) == sorted({*(c.__name__ for c in BUILTINS), "FMPCShieldError"})
    for name in errors.__all__:
        cls = getattr(errors, name)
        assert issubclass(cls, FMPCShieldError) and issubclass(cls, Exception)


@pytest.mark.parametrize("cls", list(BUILTINS), ids=lambda c: c.__name__)
def test_each_class_derives_from_the_base_and_its_builtin(cls):
    assert issubclass(cls, FMPCShieldError)
    assert issubclass(cls, BUILTINS[cls])
    assert not issubclass(FMPCShieldError, BUILTINS[cls])  # the base is no builtin's


def test_unsupported_barrier_is_an_argument_type_error_with_its_fields():
    assert issubclass(UnsupportedBarrierError, ArgumentTypeError)
    exc = UnsupportedBarrierError("ring clearance", Circle, ("Capsule",))
    assert (exc.capability, exc.barrier_type) == ("ring clearance", Circle)
    assert exc.supported == ("Capsule",)
    assert str(exc) == (
        "ring clearance: barriers of type Circle are not supported (supported: Capsule)"
    )


# ------------------------------------------------------------------- arguments, by name


def test_a_bad_value_is_an_invalid_argument_error_caught_as_value_error():
    with pytest.raises(ValueError, match="must be finite") as caught:
        Circle((np.nan, 0.0), 1.0)
    assert caught.type is InvalidArgumentError
    with pytest.raises(ValueError, match="must have last dimension 4") as caught:
        Ackermann().to_flat(np.zeros(3))
    assert caught.type is InvalidArgumentError


def test_a_value_of_the_wrong_kind_is_an_argument_type_error_caught_as_type_error():
    with pytest.raises(TypeError, match="array of real numbers") as caught:
        Circle(("a", "b"), 1.0)
    assert caught.type is ArgumentTypeError


def test_a_refused_solver_option_keeps_its_builtin_and_becomes_ours():
    """``backend_from`` names the argument; the refusal is the package's class, of the
    builtin the backend raised."""
    with pytest.raises(ValueError, match="solver_options: unknown DAQP setting") as caught:
        backend_from("daqp", {"no_such_setting": 1.0})
    assert caught.type is InvalidArgumentError
    with pytest.raises(TypeError, match="solver_options: DAQP setting 'iter_limit'") as caught:
        backend_from("daqp", {"iter_limit": 0.5})
    assert caught.type is ArgumentTypeError


# ----------------------------------------------------------------- no safe set, by name


def test_a_state_with_no_safe_set_is_a_no_safe_set_error_caught_as_value_error():
    obstacles = [Circle((10.0, 0.0), 2.0), Circle((0.0, 0.0), 1.0)]
    z = np.array([0.0, 0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="z is inside keep-out barrier 1") as caught:
        approximate_safe_set(z, obstacles)
    assert caught.type is NoSafeSetError
    with pytest.raises(NoSafeSetError, match="d is inside keep-out barrier 1"):
        contact_points(z, np.eye(4), obstacles)
    arena = KeepInEllipse((20.0, 0.0), (5.0, 3.0))
    with pytest.raises(NoSafeSetError, match="z is outside keep-in barrier 0"):
        approximate_safe_set(z, [arena])


def test_a_bad_argument_of_the_safe_set_is_no_no_safe_set_error():
    """Only a state without a safe set is the normal event; a malformed call is a refusal."""
    with pytest.raises(InvalidArgumentError, match="beta") as caught:
        approximate_safe_set(np.array([0.0, 0.0, 1.0, 0.0]), [Circle((10.0, 0.0), 2.0)], -1.0)
    assert not issubclass(caught.type, NoSafeSetError)


# ----------------------------------------------------------------- the hand-off, by name


def _attached_slot() -> InputSlot:
    slot = InputSlot()
    slot.attach()
    return slot


def test_a_step_without_a_handoff_is_a_shield_bypass_error():
    """A wrapper below the shield stepping the plant on its own (e.g. frame skipping), inside
    the shield's step; outside it, a plant stepped directly."""
    slot = _attached_slot()
    x, action = np.zeros(4), np.zeros(2)
    handoff = InputHandoff(action, action, x, None)
    slot.put(handoff)
    with shield_step(handoff):
        slot.take(action, x)
        with pytest.raises(ShieldBypassError, match="stepped it on its own") as caught:
            slot.take(action, x)
    assert isinstance(caught.value, TypeError)
    with pytest.raises(ShieldBypassError, match="it was stepped directly") as caught:
        slot.take(action, x)
    assert isinstance(caught.value, TypeError)


def test_a_changed_action_or_state_is_a_shield_bypass_error_naming_the_route():
    x, action = np.zeros(4), np.array([0.5, -0.25])
    for received, state in ((0.5 * action, x), (action, x + 1.0)):
        slot = _attached_slot()
        slot.put(InputHandoff(action, action, x, None, route=("TimeLimit", "Sticky")))
        with pytest.raises(ShieldBypassError, match="TimeLimit -> Sticky"):
            slot.take(received, state)
    slot = _attached_slot()
    slot.put(InputHandoff(action, action, x, None))
    assert slot.take(action.copy(), x.copy()).action is action  # the same bits pass
