"""Impossible custom scenes refused at reset, with the rule and the field: a goal outside the
arena or inside a barrier (static, anywhere a moving one sweeps, appearing), and a barrier
(static, a moving one's envelope, appearing) wholly outside the arena; both platforms.

Truth: scenes laid out by hand against a round arena (the car) and a box (the quadrotor),
each barrier placed a known distance inside or outside (a thin ellipse or ellipsoid whose
bounding ball meets the arena though the region does not); scenes the generators draw, which
guarantee these rules by construction, pass.
"""

from __future__ import annotations

import numpy as np
import pytest

from fmpc_shield.barriers import (
    Circle,
    Ellipse,
    Ellipsoid,
    KeepInBox,
    KeepInEllipse,
    MovingBarrier,
    Sphere,
)
from fmpc_shield.envs import AckermannBarrierEnv, QuadrotorBarrierEnv, QuadrotorScene, Scene
from fmpc_shield.errors import InvalidArgumentError
from fmpc_shield.models.quadrotor import Quadrotor

OUTSIDE = "lies wholly outside the arena: every barrier must intersect the arena"
GOAL_IN = "the goal must lie outside every barrier, static, moving"

# ------------------------------------------------------------------------------ the car

ARENA = KeepInEllipse(center=(0.0, 0.0), semi_axes=(80.0, 80.0))
START = np.array([0.0, 0.0, 0.0, 12.0])
GOAL = np.array([60.0, 0.0])
FAR = Circle(np.array([0.0, 40.0]), 3.0)  # a barrier that breaks no rule, listed first


def car(static=(), moving=(), appear=(), goal=GOAL):
    return Scene(ARENA, tuple(static), tuple(moving), START, np.asarray(goal, float), appear)


def car_mover(start, end, radius=2.0):
    return MovingBarrier(Circle(np.array(start, float), radius), np.array(end, float), 60.0)


CAR_REFUSED = {
    "goal in static": (car([FAR, Circle(GOAL, 3.0)]),
                       r"goal \[60.0, 0.0\] lies inside static\[1\] \(Circle\)"),
    "goal in moving": (car(moving=[car_mover((60.0, -20.0), (60.0, 20.0))]),
                       r"goal .* lies inside moving\[0\] \(a moving Circle: the region it sweeps"),
    "goal in appear": (car(appear=((5.0, Circle(GOAL, 3.0)),)),
                       r"goal .* inside appear\[0\] \(a Circle appearing at t = 5 s\)"),
    "goal outside": (car(goal=(0.0, 95.0)), r"the goal \[0.0, 95.0\] must lie inside the arena"),
    "static outside": (car([FAR, Circle(np.array([100.0, 0.0]), 5.0)]),
                       rf"Scene: static\[1\] \(Circle\) {OUTSIDE}"),
    "thin ellipse outside": (car([Ellipse(np.array([0.0, 86.0]), (12.0, 5.0), 0.0)]),
                             rf"static\[0\] \(Ellipse\) {OUTSIDE}"),  # 1 m out; its disc: in
    "moving outside": (car(moving=[car_mover((100.0, 0.0), (100.0, 30.0))]),
                       rf"moving\[0\] \(a moving Circle: .* Capsule .*\) {OUTSIDE}"),
    "appear outside": (car(appear=((3.0, Circle(np.array([0.0, -100.0]), 4.0)),)),
                       rf"appear\[0\] \(a Circle appearing at t = 3 s\) {OUTSIDE}"),
}  # fmt: skip


@pytest.mark.parametrize("case", CAR_REFUSED)
def test_the_car_refuses_an_impossible_scene_at_reset(case):
    scene, message = CAR_REFUSED[case]
    with pytest.raises(InvalidArgumentError, match=message) as caught:
        AckermannBarrierEnv().reset(options={"scene": scene})
    assert str(caught.value).startswith("Scene: ")


def test_the_car_takes_barriers_that_reach_into_the_arena():
    partly = [Ellipse(np.array([0.0, 84.0]), (12.0, 5.0), 0.0), Circle(np.array([82.0, 0.0]), 4)]
    inward = car_mover((100.0, 30.0), (75.0, 30.0))  # starts outside, sweeps inside
    goal_beside = Circle(GOAL + np.array([0.0, 4.0]), 3.0)  # 1 m from the goal
    env = AckermannBarrierEnv()
    env.reset(options={"scene": car([*partly, goal_beside], [inward])})
    assert len(env.barriers) == 5


# ------------------------------------------------------------------------- the quadrotor

MODEL = Quadrotor()
BOX = KeepInBox(np.zeros(3), np.array([40.0, 40.0, 15.0]))
Q_GOAL = np.array([30.0, 20.0, 5.0])
Q_FAR = Sphere(np.array([20.0, 35.0, 5.0]), 2.0)


def quad(static=(), moving=(), appear=(), goal=Q_GOAL):
    x0 = MODEL.hover(np.array([10.0, 20.0, 5.0]))
    return QuadrotorScene(BOX, tuple(static), tuple(moving), x0, np.asarray(goal, float), appear)


def quad_mover(start, end, radius=1.5):
    return MovingBarrier(Sphere(np.array(start, float), radius), np.array(end, float), 40.0)


QUAD_REFUSED = {
    "goal in static": (quad([Q_FAR, Sphere(Q_GOAL, 2.0)]), r"goal .* lies inside static\[1\]"),
    "goal in moving": (quad(moving=[quad_mover((30.0, 10.0, 5.0), (30.0, 30.0, 5.0))]),
                       r"goal .* inside moving\[0\] \(a moving Sphere: the region it sweeps"),
    "goal in appear": (quad(appear=((4.0, Sphere(Q_GOAL, 2.0)),)),
                       r"goal .* inside appear\[0\] \(a Sphere appearing at t = 4 s\)"),
    "goal outside": (quad(goal=(30.0, 50.0, 5.0)), r"goal .* must lie inside the arena"),
    "static outside": (quad([Q_FAR, Sphere(np.array([20.0, 20.0, 30.0]), 3.0)]),
                       rf"QuadrotorScene: static\[1\] \(Sphere\) {OUTSIDE}"),
    "thin ellipsoid outside": (quad([Ellipsoid(np.array([44.0, 20.0, 5.0]), (3.0, 8.0, 8.0))]),
                               rf"static\[0\] \(Ellipsoid\) {OUTSIDE}"),  # 1 m out; ball: in
    "moving outside": (quad(moving=[quad_mover((50.0, 20.0, 5.0), (60.0, 20.0, 5.0))]),
                       rf"moving\[0\] \(a moving Sphere: .*\) {OUTSIDE}"),
    "appear outside": (quad(appear=((3.0, Sphere(np.array([20.0, -10.0, 5.0]), 2.0)),)),
                       rf"appear\[0\] \(a Sphere appearing at t = 3 s\) {OUTSIDE}"),
}  # fmt: skip


@pytest.mark.parametrize("case", QUAD_REFUSED)
def test_the_quadrotor_refuses_an_impossible_scene_at_reset(case):
    scene, message = QUAD_REFUSED[case]
    with pytest.raises(InvalidArgumentError, match=message) as caught:
        QuadrotorBarrierEnv().reset(options={"scene": scene})
    assert str(caught.value).startswith("QuadrotorScene: ")


def test_the_quadrotor_takes_barriers_that_reach_into_the_arena():
    partly = [Ellipsoid(np.array([42.0, 20.0, 5.0]), (3.0, 8.0, 8.0)),
              Sphere(np.array([20.0, 20.0, 16.0]), 2.0)]  # fmt: skip
    inward = quad_mover((20.0, 50.0, 5.0), (20.0, 38.0, 5.0))
    env = QuadrotorBarrierEnv()
    env.reset(options={"scene": quad([Q_FAR, *partly], [inward])})
    assert len(env.barriers) == 5


# ------------------------------------------------------------------- drawn scenes pass


@pytest.mark.parametrize("make", [AckermannBarrierEnv, QuadrotorBarrierEnv])
def test_drawn_scenes_keep_the_rules(make):
    env = make(moving=True, appear=True, n_obstacles=(6, 9))
    for seed in range(6):
        env.reset(seed=seed)
        env.reset(options={"scene": env.scene})  # the same scene, given: accepted
    AckermannBarrierEnv(scenario="paper").reset(seed=0)  # the paper's fixed scene too
