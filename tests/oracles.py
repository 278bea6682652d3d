"""Reference formulas shared by the tests, written out from the papers and math.md.

Each is a plain function of the models' own parameters (``Ackermann().a_s``, ``speed_range``,
the control period), never a call of the code it is used to check: the exact ZOH of the flat
integrator chain and its step-by-step simulation, the car's flat state and flat maps (math.md
eq. 15) and input polytope (math.md section 3), the quadrotor's thrust and tilt, sampled
ellipse boundaries and backup rings, the car flown around its backup ring by its exact step,
random SPD matrices and random obstacles, and copies of a scene with fresh arrays.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from fmpc_shield.barriers import Barrier, Capsule, Circle, Ellipse, KeepInEllipse, rotation
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.models.quadrotor import Quadrotor

#: The paper's control period (s).
DT = 0.05
_CAR = Ackermann()
_QUAD = Quadrotor()

#: Car states ``(px, py, theta, s)`` at the commanded speeds of the paper's car.
car_states = st.tuples(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-np.pi, np.pi), st.floats(3.0, 12.0)
).map(np.array)


# ------------------------------------------------------------------ the flat integrator chain


def chain(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of the double integrator on two outputs (math.md section 2)."""
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    return np.block([[I2, dt * I2], [Z2, I2]]), np.vstack([dt**2 / 2 * I2, dt * I2])


def simulate(z: np.ndarray, v: np.ndarray, dt: float = DT) -> np.ndarray:
    """The flat states ``z_0 .. z_N`` under the inputs ``v``, step by step (``chain(dt)``)."""
    Fd, Gd = chain(dt)
    out = [z]
    for vk in v:
        out.append(Fd @ out[-1] + Gd @ vk)
    return np.array(out)


# ------------------------------------------------------------------ the car's flat maps


def flat_state(x: np.ndarray) -> np.ndarray:
    """The car's flat state ``(px, py, s cos theta, s sin theta)``."""
    return np.array([x[0], x[1], x[3] * np.cos(x[2]), x[3] * np.sin(x[2])])


def psi_inv(z: np.ndarray, v: np.ndarray, model: Ackermann = _CAR) -> np.ndarray:
    """math.md eq. 15, written out: the car's input for the flat input ``v`` at ``z``."""
    a_s, b_s = model.a_s, model.b_s
    z3, z4 = z[2], z[3]
    s = np.hypot(z3, z4)
    return np.array(
        [(z3 * v[0] + z4 * v[1] - a_s * s**2) / (b_s * s), (z3 * v[1] - z4 * v[0]) / s**3]
    )


def psi(x: np.ndarray, u: np.ndarray, model: Ackermann = _CAR) -> np.ndarray:
    """The flat input (the acceleration) of the car's input ``u`` at the state ``x``."""
    a_s, b_s = model.a_s, model.b_s
    th, s = x[2], x[3]
    along, lat = a_s * s + b_s * u[0], u[1] * s**2
    return np.array([np.cos(th) * along - np.sin(th) * lat, np.sin(th) * along + np.cos(th) * lat])


def input_rows(z: np.ndarray, model: Ackermann = _CAR) -> tuple[np.ndarray, np.ndarray]:
    """The car's input polytope (math.md section 3) as ``G v <= g``, written out."""
    a_s, b_s = model.a_s, model.b_s
    (s_min, s_max), (k_min, k_max) = model.speed_range, model.curvature_range
    w = z[2:4]
    s = np.hypot(*w)
    perp = np.array([-w[1], w[0]])
    G = np.array([w, -w, perp, -perp])
    g = np.array(
        [(s_max * b_s + a_s * s) * s, -(s_min * b_s + a_s * s) * s, k_max * s**3, -k_min * s**3]
    )
    return G, g


# ------------------------------------------------------------------ the car on its backup rings


def ring_points(backup, x: np.ndarray, n: int) -> np.ndarray:
    """``n`` points on each option's ring (``backup.circles(x)``), shape ``(2, n, 2)``."""
    centres, radii = backup.circles(x)
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    return centres[:, None, :] + radii[:, None, None] * unit


def fly(backup, x0: np.ndarray, options: np.ndarray, speeds: np.ndarray, dt: float = DT):
    """Fly each state's option with ``command`` for a full lap and a bit (``model.step``);
    returns positions ``(steps + 1, n, 2)`` and the commands."""
    model = backup.model
    u = np.array(
        [
            backup.command(x, int(k), u_hint=np.array([s, 0.0]))
            for x, k, s in zip(x0, options, speeds)
        ]
    )
    slowest = np.minimum(x0[:, 3], u[:, 0]).min()
    steps = math.ceil(2.0 * math.pi * model.min_turn_radius / (slowest * dt)) + 10
    xs = [x0]
    x = x0
    for _ in range(steps):
        x = model.step(x, u, dt)
        xs.append(x)
    return np.array(xs)[..., :2], u


# ------------------------------------------------------------------ the quadrotor


def thrust_and_tilt(a: np.ndarray, gravity: float = _QUAD.gravity) -> tuple[np.ndarray, np.ndarray]:
    """Thrust per mass and tilt from the vertical of the flat acceleration ``a`` (m/s^2)."""
    w = a + np.array([0.0, 0.0, gravity])
    c = np.linalg.norm(w, axis=-1)
    return c, np.arccos(np.clip(w[..., 2] / c, -1.0, 1.0))


# ------------------------------------------------------------------ geometry and sampling


def ellipse_boundary(center, semi_axes, angle, n: int) -> np.ndarray:
    """``n`` points of the boundary ``center + rot(angle) (a cos phi, b sin phi)``."""
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    local = np.stack([semi_axes[0] * np.cos(phi), semi_axes[1] * np.sin(phi)], axis=-1)
    return np.asarray(center) + local @ rotation(angle).T


def random_spd(rng: np.random.Generator, n: int, cond: float = 20.0) -> np.ndarray:
    """A random symmetric positive definite matrix with eigenvalues from 1 to ``cond``."""
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return V @ np.diag(np.geomspace(1.0, cond, n)) @ V.T


def random_obstacle(rng: np.random.Generator, kind, c, radius, axes, reach, width) -> Barrier:
    """A planar obstacle at ``c``: a circle (``kind == 0``, its radius drawn from ``radius``), an
    ellipse (``kind == 1``, semi-axes from ``axes``, any angle) or a capsule (its end within
    ``reach`` of ``c`` in each coordinate, its radius from ``width``)."""
    if kind == 0:
        return Circle(c, rng.uniform(*radius))
    if kind == 1:
        return Ellipse(c, rng.uniform(*axes, 2), rng.uniform(-np.pi, np.pi))
    return Capsule(c, c + rng.uniform(-reach, reach, 2), rng.uniform(*width))


def copied(scene: list[Barrier]) -> list[Barrier]:
    """New barrier objects (new arrays) with the same contents, as an env builds each step."""
    out: list[Barrier] = []
    for b in scene:
        if isinstance(b, Circle):
            out.append(Circle(b.center.copy(), b.radius))
        elif isinstance(b, Ellipse):
            out.append(Ellipse(b.center.copy(), b.semi_axes.copy(), b.angle))
        elif isinstance(b, Capsule):
            out.append(Capsule(b.start.copy(), b.end.copy(), b.radius))
        else:
            out.append(KeepInEllipse(b.center.copy(), b.semi_axes.copy(), b.angle))
    return out
