"""The gatekeeper, over both models (the car with backup circles, the point mass braking).

Truth is the plant's own integrator (``model.step``) and the barriers' own ``h`` along the
closed loop, an independent recomputation of the candidate's test, a scripted policy whose
clearances the test sets, and the policies' own calls on single states for the batched call.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import copied
from plants import CASES, Case

from fmpc_shield.barriers import (
    Circle,
    KeepOut,
    MovingBarrier,
)
from fmpc_shield.certificates.gatekeeper import Gatekeeper, GateResult

cases = pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])


def safe(case: Case, x: np.ndarray, scene) -> bool:
    z = case.model.to_flat(x)
    return all(float(b.h(z)) >= 0.0 for b in scene)


def random_candidate(case: Case, rng) -> np.ndarray:
    """A candidate inside the input box, widened on both sides (so also out of the box)."""
    lo, hi = case.model.input_lower, case.model.input_upper
    pad = 0.2 * (hi - lo)
    return rng.uniform(lo - pad, hi + pad)


# ----------------------------------------------------------------------------- safety


@cases
def test_a_charging_candidate_is_gated_and_nothing_is_hit(case):
    """A constant candidate aimed at an obstacle: the candidate applied exactly whenever its
    next state is certified (recomputed independently), inputs in the box, every state
    certified (the induction), no barrier violated, and both the candidate and the backup used."""
    scene, x, candidate = case.charge
    backup = case.one_step_backup()
    gate = Gatekeeper(case.model, backup, case.dt)
    used = {True: 0, False: 0}
    for _ in range(400):
        res = gate.step(x, candidate, scene)
        assert isinstance(res, GateResult)
        assert case.in_box(res.u) and res.certified
        clipped = case.model.clip_input(candidate)
        nxt_ok = bool(backup.certify(case.model.step(x, clipped, case.dt), scene).any())
        assert res.next_certified == nxt_ok
        if nxt_ok:
            np.testing.assert_array_equal(res.u, clipped)
            assert not res.backup_used and res.option is None
            np.testing.assert_array_equal(res.next_state, case.model.step(x, res.u, case.dt))
        else:
            assert res.backup_used and res.option is not None and res.next_state is None
            np.testing.assert_array_equal(res.u, backup.command(x, res.option, u_hint=clipped))
        used[res.backup_used] += 1
        x = case.model.step(x, res.u, case.dt)
        assert safe(case, x, scene)
    assert used[True] > 0 and used[False] > 0


@cases
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_random_candidates_never_violate(case, seed):
    """Random scenes of mixed kinds and random (also out-of-box) candidates from a certified
    start: 250 steps without a violation, all in the box, every state certified."""
    rng = np.random.default_rng(seed)
    scene = case.random_scene(rng)
    backup = case.backup()
    x = case.certified_start(rng, scene, backup)
    if x is None:
        pytest.skip("no certified start found")
    gate = Gatekeeper(case.model, backup, case.dt)
    for _ in range(250):
        res = gate.step(x, random_candidate(case, rng), scene)
        assert case.in_box(res.u) and res.certified
        x = case.model.step(x, res.u, case.dt)
        assert safe(case, x, scene)


@cases
def test_a_moving_barrier_is_certified_by_its_envelope(case):
    """The gate certifies the capsule a shuttling disc sweeps; the disc, where it is at each
    step, is never touched."""
    scene, x, candidate = case.charge
    arena = scene[0]
    a = arena.center + [0.1, -0.5] * arena.semi_axes
    b = arena.center + [0.1, 0.5] * arena.semi_axes
    moving = MovingBarrier(Circle(a, 0.1 * arena.semi_axes[1]), b, period=6.0)
    gate = Gatekeeper(case.model, case.backup(), case.dt)
    for k in range(300):
        res = gate.step(x, candidate, [arena, moving.envelope()])
        assert res.certified
        x = case.model.step(x, res.u, case.dt)
        z = case.model.to_flat(x)
        assert moving.at((k + 1) * case.dt).h(z) >= 0.0 and arena.h(z) >= 0.0


@cases
def test_an_uncertified_state_flies_the_best_option_without_raising(case):
    scene, x, candidate = case.charge
    backup = case.backup()
    gate = Gatekeeper(case.model, backup, case.dt)
    obstacle = scene[1]
    inside = x.copy()
    inside[:2] = obstacle.center  # inside an obstacle
    res = gate.step(inside, candidate, scene)
    assert not res.certified and res.backup_used and not res.next_certified
    assert res.option == int(np.argmax(backup.clearance(inside, scene)))
    assert case.in_box(res.u)


@cases
def test_clearance_takes_a_batch_of_states(case):
    """``BackupPolicy.clearance`` on a batch (what the gatekeeper asks for ``x`` and ``x+`` in
    one call): shape ``(..., num_options)``, each row the bits of its state's own call."""
    rng = np.random.default_rng(11)
    scene = case.random_scene(rng)
    backup = case.backup()
    states = case.random_states(rng, scene, 6)
    batch = backup.clearance(states, scene)
    assert batch.shape == (6, backup.num_options)
    for i, x in enumerate(states):
        assert batch[i].tobytes() == backup.clearance(x, scene).tobytes()
    grid = backup.clearance(states.reshape(2, 3, -1), scene)
    assert grid.shape == (2, 3, backup.num_options)
    assert grid.tobytes() == batch.tobytes()
    np.testing.assert_array_equal(backup.certify(states, scene), batch >= 0.0)


# ----------------------------------------------------------------------------- logic


class ScriptedPolicy:
    """A backup policy whose clearances the test sets: ``here`` at the test's state ``x0``,
    ``ahead`` at any other state (the candidate's next states)."""

    num_options = 2
    margin = 0.0

    def __init__(self, case: Case, x0: np.ndarray) -> None:
        self.case, self.x0 = case, x0
        self.here = np.array([1.0, 1.0])
        self.ahead = np.array([-1.0, -1.0])

    def clearance(self, x, barriers):
        x = np.asarray(x, float)
        if x.ndim == 2:  # a batch of states, as the protocol allows
            return np.array([self.clearance(row, barriers) for row in x])
        return (self.here if np.array_equal(x, self.x0) else self.ahead).copy()

    def certify(self, x, barriers):
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x, barriers):
        return int(np.argmax(self.clearance(x, barriers)))

    def command(self, x, option, u_hint=None):
        m = self.case.model
        return (m.input_lower, m.input_upper)[option].copy()

    def step_deviation(self, dt):
        return 0.0  # the scripted clearances are all there is


@cases
def test_gatekeeper_logic_with_a_scripted_policy(case):
    x = case.charge[1]
    policy = ScriptedPolicy(case, x)
    gate = Gatekeeper(case.model, policy, case.dt)
    cand = case.model.clip_input(case.charge[2])
    policy.ahead[:] = [-1.0, 0.5]
    res = gate.step(x, cand, [])
    assert not res.backup_used and res.next_certified and gate.option is None
    policy.ahead[:] = [-1.0, -1.0]
    policy.here[:] = [1.0, 2.0]
    res = gate.step(x, cand, [])
    assert res.backup_used and res.option == 1 and res.certified  # the best
    np.testing.assert_array_equal(res.u, case.model.input_upper)
    policy.here[:] = [3.0, 0.5]
    assert gate.step(x, cand, []).option == 1  # keeps the option being flown
    policy.here[:] = [3.0, -0.5]
    assert gate.step(x, cand, []).option == 0  # the flown one lost its certificate
    policy.here[:] = [-2.0, -0.5]
    res = gate.step(x, cand, [])
    assert res.option == 1 and not res.certified  # none certified: the best, no raise
    policy.ahead[:] = [0.0, -1.0]
    res = gate.step(x, cand, [])
    assert not res.backup_used and gate.option is None  # back to the candidate at once
    policy.ahead[:] = [-1.0, -1.0]
    policy.here[:] = [1.0, 1.0]
    gate.step(x, cand, [])
    assert gate.option == 0
    gate.reset()
    assert gate.option is None


@cases
def test_step_is_step_unchecked_after_validation(case):
    """``step`` on raw input equals ``step_unchecked`` on the validated, clipped input; the
    result keeps the candidate as given."""
    rng = np.random.default_rng(4)
    scene = case.random_scene(rng)
    x = case.certified_start(rng, scene, case.backup())
    assert x is not None
    a, b = (Gatekeeper(case.model, case.backup(), case.dt) for _ in range(2))
    for _ in range(40):
        cand = random_candidate(case, rng)
        ra = a.step(list(x), list(cand), scene)
        rb = b.step_unchecked(x, case.model.clip_input(cand), tuple(scene))
        np.testing.assert_array_equal(ra.candidate_u, cand)
        assert same_gate_result(ra, rb, compare_candidate=False)
        x = case.model.step(x, ra.u, case.dt)


@cases
def test_gatekeeper_validation(case):
    model, backup = case.model, case.backup()
    with pytest.raises(ValueError, match="dt"):
        Gatekeeper(model, backup, 0.0)
    with pytest.raises(TypeError, match="FlatSystem"):
        Gatekeeper("car", backup, case.dt)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="BackupPolicy"):
        Gatekeeper(model, object(), case.dt)  # type: ignore[arg-type]
    gate = Gatekeeper(model, backup, case.dt)
    x = case.charge[1]
    u = model.clip_input(case.charge[2])
    with pytest.raises(ValueError, match="x"):
        gate.step(np.array([0.0, np.nan, 0.0, 5.0]), u, [])
    with pytest.raises(ValueError, match="u_candidate"):
        gate.step(x, np.array([5.0]), [])
    with pytest.raises(TypeError, match="sequence of Barrier"):
        gate.step(x, u, Circle((5.0, 5.0), 1.0))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="envelope"):
        gate.step(x, u, [MovingBarrier(Circle((5.0, 5.0), 1.0), (9.0, 5.0), 3.0)])
    with pytest.raises(TypeError, match="KeepOut"):
        gate.step(x, u, [KeepOut(lambda z: z[0], lambda z: z, lambda z: z)])
    policy = ScriptedPolicy(case, x)
    policy.here = np.array([np.nan, 1.0])
    with pytest.raises(ValueError, match="clearance"):
        Gatekeeper(model, policy, case.dt).step(x, u, [])


# ------------------------------------------------------------- fresh clearances, exact copies


class Fresh:
    """The case's backup through a new instance for every call."""

    def __init__(self, case: Case) -> None:
        self.case = case
        self.num_options = case.one_step_backup().num_options
        self.margin = case.one_step_backup().margin

    def clearance(self, x, barriers):
        return self.case.one_step_backup().clearance(x, barriers)

    def certify(self, x, barriers):
        return self.clearance(x, barriers) >= 0.0

    def best_option(self, x, barriers):
        return int(np.argmax(self.clearance(x, barriers)))

    def command(self, x, option, u_hint=None):
        return self.case.one_step_backup().command(x, option, u_hint=u_hint)

    def step_deviation(self, dt):
        return self.case.one_step_backup().step_deviation(dt)


def same_gate_result(a: GateResult, b: GateResult, compare_candidate: bool = True) -> bool:
    names = ["u", "clearance", "next_clearance", "next_state"]
    for name in names + (["candidate_u"] if compare_candidate else []):
        va, vb = getattr(a, name), getattr(b, name)
        if (va is None) != (vb is None):
            return False
        if va is not None and (va.dtype != vb.dtype or va.tobytes() != vb.tobytes()):
            return False
    return (a.backup_used, a.certified, a.option, a.next_certified) == (
        b.backup_used,
        b.certified,
        b.option,
        b.next_certified,
    )


@cases
@pytest.mark.parametrize("seed", [3, 2024])
def test_gatekeeper_equals_a_fresh_one_over_a_closed_loop(case, seed):
    """Over 200 closed-loop steps (random, also out-of-box candidates, so the backup is flown
    too; the barrier list rebuilt from new objects every other step) the gatekeeper gives
    exactly the GateResults of one whose backup is a new instance on every call."""
    rng = np.random.default_rng(seed)
    scene = case.random_scene(rng)
    x0 = case.certified_start(rng, scene, case.one_step_backup(), 500)
    assert x0 is not None, "no certified start found"
    candidates = [random_candidate(case, rng) for _ in range(200)]
    scenes = [copied(scene) if k % 2 else scene for k in range(200)]

    fresh = Gatekeeper(case.model, Fresh(case), case.dt)
    x, expected = x0.copy(), []
    for u, sc in zip(candidates, scenes):
        expected.append(fresh.step(x, u, sc))
        x = case.model.step(x, expected[-1].u, case.dt)

    gate = Gatekeeper(case.model, case.one_step_backup(), case.dt)
    x = x0.copy()
    for k, (u, sc) in enumerate(zip(candidates, scenes)):
        res = gate.step(x, u, sc)
        assert same_gate_result(res, expected[k]), k
        x = case.model.step(x, res.u, case.dt)
    applied = sum(not r.backup_used for r in expected)
    assert 0 < applied < len(expected)  # both paths were exercised


@cases
def test_in_place_mutation_is_seen_on_the_next_step(case):
    """An obstacle's centre mutated in place between two steps: the next step's clearance is
    the fresh one, not the clearance of the old barrier."""
    scene, x, _ = case.charge
    arena = scene[0]
    obstacle = Circle(arena.center + [0.3, 0.1] * arena.semi_axes, 0.1 * arena.semi_axes[1])
    scene = [arena, obstacle]
    gate = Gatekeeper(case.model, case.one_step_backup(), case.dt)
    cand = case.model.clip_input(np.zeros(case.model.input_dim) + case.charge[2])
    first = gate.step(x, cand, scene)
    assert not first.backup_used
    x1 = first.next_state
    obstacle.center[:] = case.model.to_flat(x1)[:2] + [1.0, 0.0]
    truth = Fresh(case).clearance(x1, scene)
    assert truth.tobytes() != first.next_clearance.tobytes()  # the mutation matters
    res = gate.step(x1, cand, scene)
    assert res.clearance.tobytes() == truth.tobytes()


@cases
def test_results_are_private_and_copies_go_on_exactly(case):
    """Results handed out do not alias the gatekeeper's state; copies (pickle, deepcopy) go
    on giving exactly the original's results; ``reset`` forgets the option flown."""
    scene, x, cand = case.charge
    cand = case.model.clip_input(0.5 * cand)
    gate = Gatekeeper(case.model, case.one_step_backup(), case.dt)
    res = gate.step(x, cand, scene)
    assert not res.backup_used
    res.next_clearance[:] = -123.0  # a caller scribbling on its result
    x1 = res.next_state
    again = gate.step(x1, cand, scene)
    assert again.clearance.tobytes() == Fresh(case).clearance(x1, scene).tobytes()
    again.clearance[:] = -7.0
    x2 = case.model.step(x1, again.u, case.dt)
    clones = [pickle.loads(pickle.dumps(gate)), copy.deepcopy(gate)]
    expected = gate.step(x2, cand, scene)
    for clone in clones:
        assert same_gate_result(clone.step(x2, cand, scene), expected)
    gate.reset()
    assert gate.option is None
