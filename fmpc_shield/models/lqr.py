"""Discrete LQR: the paper's nominal controller and the FMPC-CLF-CBF terminal cost (Section V)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from fmpc_shield._validate import finite_array
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["LQRController", "dlqr"]

Array = NDArray[np.float64]


def _check_weight(M: Array, name: str, *, definite: bool) -> Array:
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise InvalidArgumentError(f"{name} must be a square matrix, got shape {M.shape}")
    if not np.allclose(M, M.T):
        raise InvalidArgumentError(f"{name} must be symmetric")
    low = np.linalg.eigvalsh(M)[0]
    if (definite and low <= 0.0) or low < -1e-12:
        rule = "positive definite" if definite else "positive semi-definite"
        raise InvalidArgumentError(f"{name} must be {rule}, smallest eigenvalue {low:.3g}")
    return M


def dlqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> tuple[Array, Array]:
    """Infinite-horizon discrete LQR: ``K = (R + B^T P B)^-1 B^T P A`` with ``P`` from the DARE.

    Returns ``(K, P)``; ``u = -K x`` minimises ``sum x^T Q x + u^T R u``.
    """
    A = finite_array(A, "A")
    B = finite_array(B, "B")
    Q = _check_weight(finite_array(Q, "Q"), "Q", definite=False)
    R = _check_weight(finite_array(R, "R"), "R", definite=True)
    if A.shape != Q.shape or B.shape != (A.shape[0], R.shape[0]):
        raise InvalidArgumentError(
            f"dlqr: shapes A {A.shape}, B {B.shape}, Q {Q.shape}, R {R.shape} disagree"
        )
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


@dataclass(frozen=True)
class LQRController:
    """Nominal flat-input controller ``v = -K (z - z_goal)`` (math.md section 8).

    Attributes:
        Fd, Gd: discrete flat dynamics.
        goal: flat goal state ``z_goal``.
        Q, R: LQR weights (paper: ``diag(2, 2, 1, 1)`` and ``3 I``).
        K: the gain (derived).
    """

    Fd: Array
    Gd: Array
    goal: Array
    Q: Array
    R: Array
    K: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        goal = finite_array(self.goal, "goal", shape=(np.asarray(self.Fd).shape[0],))
        K, _ = dlqr(self.Fd, self.Gd, self.Q, self.R)
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "K", K)

    def __call__(self, z: ArrayLike) -> Array:
        """Flat nominal input at flat state ``z``."""
        return -self.K @ (finite_array(z, "z", shape=self.goal.shape) - self.goal)
