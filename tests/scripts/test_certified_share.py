"""Tests of ``scripts/certified_share.py`` on tiny budgets: hand-made recorded trajectories
with known answers, and the shares against independent per-state computations.

Truth: a straight path along the middle of a 200 m arena is certified by every certificate
(a 10 m ring fits anywhere there) and passes the shield unchanged; a car at 12 m/s half a
metre from a wall it heads into cannot turn (10 m radius) or slow (speed >= 3 m/s) in time.
The shares are recomputed one state at a time with the certificates' own ``certify`` and, for
the committed sense, by trying every switch step with a fresh rollout of the prefix.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from fmpc_shield.barriers import Circle, KeepInEllipse, MovingBarrier
from fmpc_shield.barriers.timed import KnownMotion
from fmpc_shield.envs.geometry import signed_clearance
from fmpc_shield.models.ackermann import Ackermann
from fmpc_shield.shield import Shield

ROOT = Path(__file__).resolve().parents[2]
DT = 0.05


@pytest.fixture(scope="module")
def cs():
    path = ROOT / "scripts" / "certified_share.py"
    spec = importlib.util.spec_from_file_location("_certified_share_test", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def model():
    return Ackermann()


@pytest.fixture(scope="module")
def certs(cs, model):
    return cs.certificates(model, DT, 0.2, dense_holds=5)


class _Scene:
    def __init__(self, arena, static=(), moving=()):
        self.arena, self.static, self.moving = arena, tuple(static), tuple(moving)


def _episode(cs, model, x0, u, steps, barriers):
    X = [np.asarray(x0, float)]
    for _ in range(steps):
        X.append(model.step(X[-1], np.asarray(u, float), DT))
    ep = cs.Recorded(0, _Scene(barriers[0], barriers[1:]), DT, np.array(X), np.tile(u, (steps, 1)))
    ep.barriers = [barriers] * steps
    ep.certification = [barriers] * steps
    ep.appeared = [()] * steps
    return ep


def _straight(cs, model, steps=30):
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(200.0, 200.0))
    return _episode(cs, model, [-50.0, 0.0, 0.0, 6.0], [6.0, 0.0], steps, (arena,))


def _into_wall(cs, model, steps=5):
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(200.0, 200.0))
    wall = Circle(center=np.array([50.5, 0.0]), radius=50.0)  # its face 0.5 m ahead
    return _episode(cs, model, [0.0, 0.0, 0.0, 12.0], [12.0, 0.0], steps, (arena, wall))


def test_a_straight_path_far_from_barriers_is_certified_and_accepted(cs, model, certs):
    ep = _straight(cs, model)
    shares = cs.agent_shares([ep], certs, "env", horizon=50)
    assert shares["states"] == 30
    for key in ("old", "new", "committed", "dense", "either"):
        assert shares[key] == 1.0, key
    accept = cs.acceptance([ep], lambda: Shield(model, DT), "env", old=False)
    assert accept == {"steps": 30, "accepted": 1.0, "accepted_1e-3": 1.0, "gate_admits": 1.0}


def test_a_state_heading_into_a_wall_at_max_speed_is_not_certified(cs, model, certs):
    ep = _into_wall(cs, model)
    x = ep.states[0]
    assert not certs["old"].certify(x, ep.certification[0]).any()
    assert not certs["new"].certify(x, ep.certification[0]).any()
    assert not certs["dense"].certify(x, ep.certification[0]).any()
    assert not cs.committed_certified(certs["new"], x, ep.inputs, DT, ep.certification[0])
    shares = cs.agent_shares([ep], certs, "env", horizon=50)
    assert shares["states"] == 5 and shares["new"] == shares["committed"] == 0.0


def _committed_by_hand(cert, x, U, barriers):
    """Every switch step j: a fresh rollout of j inputs, all its steps clear, an option
    certified at its end (one state at a time)."""
    for j in range(1, len(U) + 1):
        X = cert.rollout(x, U[:j], DT)
        if not (cert.step_clearance(X, U[:j], DT, barriers, 0.0) >= 0.0).all():
            return False  # a later switch step holds this prefix too
        if (cert.switch_clearance(X[-1:], np.array([j * DT]), barriers)[0] >= 0.0).any():
            return True
    return False


def test_the_shares_match_per_state_computations(cs, model, certs):
    """A scene with a disc on the path and a moving disc: the batched, grouped shares equal
    the per-state ones; the old certificate sees the envelope, the new one the motion."""
    rng = np.random.default_rng(3)
    arena = KeepInEllipse(center=(0.0, 0.0), semi_axes=(60.0, 45.0))
    disc = Circle(center=np.array([20.0, 3.0]), radius=4.0)
    # a slow disc far up its segment: the envelope walls the path off, the motion does not
    mover = MovingBarrier(Circle(np.array([0.0, 40.0]), 2.0), np.array([0.0, -40.0]), 60.0)
    U = np.column_stack([rng.uniform(3, 12, 60), rng.uniform(-0.1, 0.1, 60)])
    X = [np.array([-20.0, 0.0, 0.0, 8.0])]
    for u in U:
        X.append(model.step(X[-1], u, DT))
    scene = _Scene(arena, (disc,), (mover,))
    ep = cs.Recorded(0, scene, DT, np.array(X), U)
    ep.appeared = [()] * len(U)
    ep.barriers = [(arena, disc, mover.at(k * DT)) for k in range(len(U))]
    ep.certification = [(arena, disc, mover.envelope())] * len(U)
    seen = {}
    for motion in ("env", "known"):
        rows = [cs.certification(ep, k, motion) for k in range(len(U))]
        if motion == "known":
            assert isinstance(rows[7][2], KnownMotion) and rows[7][2].now == 7 * DT
        old = [certs["old"].certify(x, cs.envelopes(r)).any() for x, r in zip(X, rows)]
        new = [certs["new"].certify(x, r).any() for x, r in zip(X, rows)]
        dense = [certs["dense"].certify(x, r).any() for x, r in zip(X, rows)]
        com = [
            _committed_by_hand(certs["new"], X[k], U[k : k + 10], rows[k]) for k in range(len(U))
        ]
        shares = cs.agent_shares([ep], certs, motion, horizon=10)
        assert shares["old"] == pytest.approx(np.mean(old))
        assert shares["new"] == pytest.approx(np.mean(new))
        assert shares["dense"] == pytest.approx(np.mean(dense))
        assert shares["committed"] == pytest.approx(np.mean(com))
        assert shares["either"] == pytest.approx(np.mean(np.array(new) | np.array(com)))
        seen[motion] = shares
    assert seen["env"]["old"] == seen["known"]["old"]  # the old one always sees envelopes
    assert seen["env"]["committed"] < seen["known"]["committed"] < 1.0
    accept = cs.acceptance([ep], lambda: Shield(model, DT), "known", old=False)
    assert accept["steps"] == len(U) and 0.0 <= accept["accepted"] <= 1.0


def test_groups_keep_runs_of_one_object(cs):
    a, b = (1,), (2,)
    assert cs.groups([a, a, b, b, b, a]) == [(0, 2), (2, 5), (5, 6)]
    c, d = tuple([1]), tuple([1])  # equal, two objects: the env's tuples go by identity
    assert cs.groups([c, d, d]) == [(0, 1), (1, 3)]


def test_free_states_are_clear_in_the_arena_and_in_the_box(cs, model):
    arena = KeepInEllipse(center=(40.0, 0.0), semi_axes=(60.0, 45.0))
    barriers = (arena, Circle(np.array([40.0, 0.0]), 10.0), Circle(np.array([0.0, 10.0]), 5.0))
    rng = np.random.default_rng(0)
    X = cs.free_states(arena, barriers, 500, model.speed_range, 0.2, rng)
    assert X.shape == (500, 4)
    for b in barriers:
        d = np.array([signed_clearance(b, p) for p in X[:, :2]])
        assert (d >= 0.2 - 1e-9).all()
        assert cs.point_clearance(b, X[:, :2]) == pytest.approx(d, abs=1e-9)
    assert ((X[:, 3] >= 3.0) & (X[:, 3] <= 12.0)).all()
    assert ((X[:, 2] >= -np.pi) & (X[:, 2] <= np.pi)).all()
    # uniform in the arena: about the area share of the inner disc's annulus is missing
    assert abs(X[:, 0].mean() - 40.0) < 5.0


def test_record_and_the_table(cs):
    class Straight:
        def predict(self, obs, deterministic=True):
            return np.array([0.0, 0.0], dtype=np.float32), None

    kept, played = cs.record(Straight(), {}, 2, 1_000_000)
    assert played == 2
    for ep in kept:
        assert len(ep.states) == len(ep.inputs) + 1 == len(ep.barriers) + 1
    fam = {"agent": dict.fromkeys(("old", "new", "committed", "either", "dense"), 0.5)}
    fam["agent"]["states"] = 10
    fam.update(
        played=2,
        kept=1,
        target=0.97,
        accept_new=dict.fromkeys(("accepted", "accepted_1e-3", "gate_admits"), 0.9),
    )
    free = {"states": 4, "old": 0.1, "new": 0.2, "dense": 0.3}
    fam.update(accept_old=dict.fromkeys(("accepted", "accepted_1e-3", "gate_admits"), 0.8))
    fam["free"] = free
    md = cs.markdown(
        {"settings": {"dense_options": 22, "episodes": 2}, "families": {"default": fam}}
    )
    assert "| default scenes |" in md and "**0.500**" in md and "22 options" in md
    assert "(of 2 played) | 1 |" in md and "| 0.800 |" in md


def test_main_on_a_tiny_budget(cs, tmp_path):
    """The whole script with an untrained policy: the files it writes and their keys."""
    from stable_baselines3 import PPO

    from fmpc_shield.agents.evaluate import make_env

    env = make_env("fmpc_shield/AckermannBarriers-v0")
    path = tmp_path / "untrained.zip"
    PPO("MlpPolicy", env, n_steps=64, batch_size=64, device="cpu", seed=0).save(path)
    env.close()
    out = tmp_path / "out"
    argv = ["--model", str(path), "--out", str(out), "--episodes", "2", "--free-states", "30"]
    argv += ["--free-scenes", "2", "--families", "hard_moving", "--dense-holds", "2"]
    result = cs.main([*argv, "--no-progress"])
    assert (out / "model.zip").is_file() and (out / "certified_share.md").is_file()
    saved = json.loads((out / "certified_share.json").read_text())
    row = saved["families"]["hard_moving"]
    assert row == json.loads(json.dumps(result["families"]["hard_moving"]))
    assert row["played"] == 2 and row["free"]["states"] >= 30
    assert saved["settings"]["dense_options"] == 10
    assert 0.0 <= row["free"]["dense"] <= 1.0 and row["env_config"]["moving"]
