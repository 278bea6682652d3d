"""Tests of what ``AckermannBarrierEnv`` reports and accepts about safety: the continuous path
cost beside the sample cost, uncertified steps, and the checks of a scene at ``reset``.

Truth: the path geometry is laid out by hand (the car's arc of curvature 0.1 from the origin
is the circle of radius 10 about ``(0, 10)``), and dense simulation of the step with
``model.step``; the certificate's verdicts by sampling the backup rings
(``env_truth.ring_clearance``).
"""

from __future__ import annotations

import numpy as np
import pytest
from env_truth import ring_clearance

from fmpc_shield.barriers import Circle, Ellipse, KeepInEllipse, MovingBarrier
from fmpc_shield.certificates.circles import BackupCircles
from fmpc_shield.envs import AckermannBarrierEnv, Scene, generate_scene
from fmpc_shield.envs.car.config import SceneConfig
from fmpc_shield.models.ackermann import Ackermann

ARENA = KeepInEllipse(center=(0.0, 0.0), semi_axes=(80.0, 80.0))
START = np.array([0.0, 0.0, 0.0, 12.0])
GOAL = np.array([60.0, 0.0])
FULL_LEFT = np.array([1.0, 1.0], dtype=np.float32)  # s_c = 12 m/s, kappa = 0.1 1/m
STRAIGHT = np.array([1.0, 0.0], dtype=np.float32)  # s_c = 12 m/s, kappa = 0


def scene(static=(), moving=(), x0=START, goal=GOAL, arena=ARENA):
    return Scene(arena, tuple(static), tuple(moving), np.asarray(x0, float), goal)


def dense_min_clearance(x, u, dt, disc, n=10_000):
    """Least distance (m) from the dense path of one step to ``disc``'s boundary."""
    model, worst = Ackermann(), np.inf
    for _ in range(n):
        x = model.step(x, u, dt / n)
        worst = min(worst, float(np.linalg.norm(x[:2] - disc.center) - disc.radius))
    return worst


# ----------------------------------------------------------------------------- the cost


def _on_the_left_turn(step, offset, radius):
    """A disc of ``radius`` whose boundary is ``offset`` (m) outside the left turn from
    ``START`` (the circle of radius 10 about (0, 10)) at the middle of step ``step`` (1-based):
    12 m/s with kappa = 0.1 turns 0.06 rad per step; the rings of the start are that circle and
    the one about (0, -10), which the disc, a quarter turn on, stays far from."""
    mid = 0.06 * (step - 0.5)
    outward = np.array([np.sin(mid), -np.cos(mid)])
    return Circle(np.array([0.0, 10.0]) + (10.0 + radius + offset) * outward, radius)


def test_a_dip_between_samples_costs_though_both_samples_are_clear():
    disc = _on_the_left_turn(20, -5e-3, 0.05)  # 5 mm into the path mid-step, 0.3 m from ends
    env = AckermannBarrierEnv()
    env.reset(options={"scene": scene([disc])})
    for _ in range(19):
        assert env.step(FULL_LEFT)[4]["cost"] == 0.0
    x = env.state
    _, reward, terminated, _, info = env.step(FULL_LEFT)
    depth = -dense_min_clearance(x, np.array([12.0, 0.1]), 0.05, disc)
    assert depth == pytest.approx(5e-3, abs=1e-5)  # the layout is what it says
    assert info["min_barrier"] > 0.0 and info["sample_cost"] == 0.0
    assert info["cost"] == 1.0 and terminated and reward < -40.0


def test_a_moving_barrier_crossing_between_samples_costs():
    # Straight at 12 m/s: at t = 0.475 s (the middle of step 10) the car is at (5.7, 0), where a
    # 5 cm disc crossing the path at 1 m/s is centred at that instant; at the samples it is
    # 2.5 cm to the side, farther than 0.3 m from the car.
    segment, period, t_cross = np.array([0.0, 1.0]), 3.0, 0.475
    phase = np.pi / 2 - 2 * np.pi * t_cross / period  # frac = 1/2 at t_cross
    base = Circle(np.array([5.7, -0.5]), 0.05)
    mover = MovingBarrier(base, base.center + segment, period=period, phase=phase)
    np.testing.assert_allclose(mover.center_at(t_cross), [5.7, 0.0], atol=1e-12)
    env = AckermannBarrierEnv()
    env.reset(options={"scene": scene(moving=[mover])})
    costs = [env.step(STRAIGHT)[4] for _ in range(10)]
    assert [i["cost"] for i in costs] == [0.0] * 9 + [1.0]
    assert all(i["sample_cost"] == 0.0 for i in costs)


def test_a_clear_path_costs_nothing():
    disc = _on_the_left_turn(20, 1e-2, 0.04)  # 1 cm clear of the path
    env = AckermannBarrierEnv()
    env.reset(options={"scene": scene([disc])})
    for _ in range(19):
        env.step(FULL_LEFT)
    x = env.state
    info = env.step(FULL_LEFT)[4]
    clearance = dense_min_clearance(x, np.array([12.0, 0.1]), 0.05, disc)
    assert clearance == pytest.approx(1e-2, abs=1e-6)
    assert info["cost"] == info["sample_cost"] == 0.0


# ----------------------------------------------------------------------- uncertified steps


def test_uncertified_steps_are_counted_whatever_came_before():
    # Straight at the arena wall from the centre: certified at the start, then no ring fits.
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(30.0, 30.0))
    env = AckermannBarrierEnv(terminate_on_violation=False)
    _, info = env.reset(options={"scene": scene(arena=arena, goal=np.array([-10.0, 0.0]))})
    assert info["uncertified"] is False and info["uncertified_steps"] == 0
    flags = []
    for _ in range(60):
        info = env.step(STRAIGHT)[4]
        clearance = ring_clearance(env.state, env.certification_barriers).max() - 0.2
        if abs(clearance) > 1e-2:  # the sampled rings decide (away from the threshold)
            assert info["uncertified"] is bool(clearance < 0.0)
        flags.append(info["uncertified"])
    assert flags[-1] and info["uncertified_steps"] == sum(flags) == env.events.uncertified
    assert info["uncertified_steps"] > 10  # every uncertified step, not only the first


# ----------------------------------------------------------------- the scene at reset


@pytest.mark.parametrize("speed", [0.0, -5.0, 100.0, 2.9])
def test_reset_refuses_a_start_speed_outside_the_cars_range(speed):
    env = AckermannBarrierEnv()
    x0 = np.array([0.0, 0.0, 0.0, speed])
    with pytest.raises(ValueError, match=r"start speed x0\[3\] must lie in the car's speed range"):
        env.reset(options={"scene": scene(x0=x0)})


def test_reset_refuses_a_start_or_goal_outside_the_arena_or_inside_a_barrier():
    env = AckermannBarrierEnv()
    with pytest.raises(ValueError, match=r"start x0.* must lie inside the arena"):
        env.reset(options={"scene": scene(x0=[90.0, 0.0, 0.0, 6.0])})
    with pytest.raises(ValueError, match=r"goal .* must lie inside the arena"):
        env.reset(options={"scene": scene(goal=np.array([0.0, 95.0]))})
    with pytest.raises(ValueError, match="lies inside barrier 0"):
        env.reset(options={"scene": scene([Circle(np.array([1.0, 0.0]), 2.0)])})
    mover = MovingBarrier(Circle(np.array([1.0, 0.0]), 2.0), np.array([40.0, 0.0]), period=90.0)
    with pytest.raises(ValueError, match=r"lies inside barrier 0 .*t = 0"):
        env.reset(options={"scene": scene(moving=[mover])})


def test_reset_refuses_an_uncertified_start_by_the_certificate_in_use():
    # rings about (0, +-10): a disc 0.5 m outside the right one leaves only it certified
    # with margin 0.2, and neither with margin 1.0 (the left one is cut by the other disc)
    blockers = [Circle(np.array([0.0, 20.0]), 1.0), Circle(np.array([0.0, -20.5]), 0.01)]
    start = scene(blockers)
    assert ring_clearance(START, [ARENA, *blockers]).max() == pytest.approx(0.49, abs=1e-3)
    env = AckermannBarrierEnv()
    env.reset(options={"scene": start})  # the env's own certificate, margin 0.2
    env.attach(BackupCircles(Ackermann(), margin=1.0))
    with pytest.raises(ValueError, match=r"not certified.*margin 1.0 m"):
        env.reset(options={"scene": start})
    # the env's own certificate (BackupArcs: holds, then rings): an arena of radius 20.6 m
    # leaves every option at most 0.6 m from its wall, certified with margin 0.2, not 1.0
    small = scene(arena=KeepInEllipse(center=(0.0, 0.0), semi_axes=(20.6, 20.6)), goal=GOAL / 6)
    AckermannBarrierEnv().reset(options={"scene": small})
    with pytest.raises(ValueError, match="not certified"):
        AckermannBarrierEnv(margin=1.0).reset(options={"scene": small})


def test_random_scenes_are_certified_by_the_attached_certificate():
    env = AckermannBarrierEnv(n_obstacles=(8, 10))
    env.attach(BackupCircles(Ackermann(), margin=1.5))
    for seed in range(5):
        env.reset(seed=seed)
        assert ring_clearance(env.state, env.certification_barriers).max() >= 1.5 - 1e-3
    default = generate_scene(np.random.default_rng(3), SceneConfig())
    env = AckermannBarrierEnv()
    env.reset(seed=0, options={"scene": default})  # drawn with the default margin: accepted
    np.testing.assert_array_equal(env.state, default.x0)


def test_paper_scene_is_checked_against_the_attached_certificate():
    env = AckermannBarrierEnv(scenario="paper")
    env.reset(seed=0)
    env.attach(BackupCircles(Ackermann(), margin=20.0))
    with pytest.raises(ValueError, match="not certified"):
        env.reset(seed=0)


@pytest.mark.parametrize(("major", "minor"), [(20.0, 1e-5), (5.0, 1e-7)])
def test_a_too_thin_ellipse_is_refused_where_the_scene_enters(major, minor):
    thin = Ellipse(np.array([30.0, 30.0]), np.array([major, minor]), 0.3)
    with pytest.raises(ValueError, match=r"static\[0\].*minor/major ratio.*at least 1e-05"):
        scene([thin])
    mover = MovingBarrier(thin, np.array([35.0, 30.0]), period=20.0)
    with pytest.raises(ValueError, match=r"moving\[0\].*ratio"):
        scene(moving=[mover])
    with pytest.raises(ValueError, match=r"appear\[0\].*ratio"):
        Scene(ARENA, (), (), START, GOAL, ((1.0, thin),))
    fine = Ellipse(np.array([30.0, 30.0]), np.array([major, major * 1e-5]), 0.3)
    env = AckermannBarrierEnv()
    env.reset(options={"scene": scene([fine])})  # at the limit: the certificate handles it
    assert env.step(STRAIGHT)[4]["cost"] == 0.0


def test_a_shielded_env_takes_the_gatekeepers_verdict_only_when_it_is_exact():
    """Under a shield with committed trajectories (the car's ``BackupArcs``) the env's verdict
    is the plant's committed trajectory: ``info["uncertified"]`` is False exactly while the
    handoff holds one, which stays clear of the certification barriers after the step's
    events (moving barriers in time, appeared ones admitted only where it stays clear)."""
    from fmpc_shield.wrappers import FMPCShield

    env = FMPCShield(
        AckermannBarrierEnv(moving=True, appear=True, n_appear=3, appear_time=(0.2, 3.0))
    )
    plant, rng = env.unwrapped, np.random.default_rng(3)
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(120):
            _, _, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, 2))
            committed = plant._handoff.committed
            assert committed is not None and not info["uncertified"]
            assert committed.clearance(plant.certification_barriers) >= 0.0
            if terminated or truncated:
                break
