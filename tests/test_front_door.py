"""The front door: ``fmpc_shield.__all__`` holds every platform's public names, the errors and
the extension protocols, each the object of its home module; the package docstring tells the
registered ids and the subpackages as they are."""

from __future__ import annotations

import importlib

import fmpc_shield
from fmpc_shield import errors
from fmpc_shield.registration import ENV_IDS

#: Each public name's home (the module or subpackage that defines or states it).
HOMES = {
    "fmpc_shield.models": ["Ackermann", "DoubleIntegrator", "FlatSystem", "Quadrotor"],
    "fmpc_shield.barriers": [
        "Barrier", "Capsule", "Circle", "Ellipse", "Ellipsoid", "KeepInBox", "KeepInEllipse",
        "KeepInEllipsoid", "KnownMotion", "MovingBarrier", "SpeedBoundedBarrier", "Sphere",
        "ConvexPolygon", "KeepInPolygon", "Box",
    ],
    "fmpc_shield.certificates": [
        "BackupArcs", "BackupCircles", "BackupPolicy", "BrakingBackup", "Gatekeeper",
        "HoverBraking",
    ],
    "fmpc_shield.filters": [
        "ECBF", "FMPCCBF", "FMPCCLFCBF", "FilterResult", "FilterStatus", "SafetyFilter",
    ],
    "fmpc_shield.qp": ["MPCParams"],
    "fmpc_shield.errors": list(errors.__all__),
    "fmpc_shield.interface": ["InputHandoff", "InputSlot", "ShieldableEnv"],
    "fmpc_shield.shield": ["Shield", "ShieldResult"],
    "fmpc_shield.wrappers": ["FMPCShield"],
}  # fmt: skip


def test_all_is_every_platforms_public_names_from_their_homes():
    expected = {name for names in HOMES.values() for name in names} | {"__version__"}
    assert set(fmpc_shield.__all__) == expected
    assert len(fmpc_shield.__all__) == len(expected)
    for home, names in HOMES.items():
        module = importlib.import_module(home)
        for name in names:
            assert getattr(fmpc_shield, name) is getattr(module, name), name


def test_the_errors_keep_their_builtin_bases():
    assert issubclass(fmpc_shield.InvalidArgumentError, ValueError)
    assert issubclass(fmpc_shield.ArgumentTypeError, TypeError)
    assert issubclass(fmpc_shield.ShieldBypassError, TypeError)
    for name in errors.__all__:
        assert issubclass(getattr(fmpc_shield, name), fmpc_shield.FMPCShieldError)


def test_the_docstring_tells_the_ids_and_the_subpackages():
    doc = " ".join(fmpc_shield.__doc__.split())
    assert len(ENV_IDS) == 8 and "registers eight Gymnasium ids" in doc
    for stem in ("AckermannBarriers", "QuadrotorBarriers"):
        assert f"fmpc_shield/{stem}-v0" in doc
        for suffix in ("", "Shielded", "Constrained", "ConstrainedShielded"):
            assert f"fmpc_shield/{stem}{suffix}-v0" in ENV_IDS
    for suffix in ("Shielded", "Constrained", "ConstrainedShielded"):
        assert f"``...{suffix}-v0``" in doc
    for package in ("models", "barriers", "safe_set", "certificates", "qp", "filters"):
        assert f"``{package}``" in doc
        importlib.import_module(f"fmpc_shield.{package}")
