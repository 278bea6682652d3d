"""Tests of ``fmpc_shield.agents.counters.SafetyCounters``.

Truth: hand-written step records, and for generated streams of steps the counts tallied
directly from the flags each step was built from (not from any ``info`` parsing). Counting
a stream in pieces and adding the pieces must give the count of the whole stream.
"""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmpc_shield.agents.counters import COUNTER_FIELDS, SafetyCounters


def _shield(intervened, backup, infeasible, certified, correction):
    return {
        "intervened": intervened,
        "backup_used": backup,
        "infeasible": infeasible,
        "certified": certified,
        "correction": correction,
        "xi": 0.0,
        "status": "optimal",
    }


def test_record_counts_each_flag_of_hand_written_steps() -> None:
    counters = SafetyCounters()
    counters = counters.record({"cost": 0.0, "is_success": False})  # unshielded
    counters = counters.record({"cost": 1.0, "shield": _shield(1, 1, 0, 1, 0.5)})
    counters = counters.record({"cost": 0.0, "shield": _shield(0, 0, 1, 0, 0.0)})
    counters = counters.record({"cost": 1.0, "shield": _shield(1, 0, 0, 0, 0.2)})
    last = {"cost": 0.0, "is_success": True, "not_viable_events": 2}
    counters = counters.record(last).end_episode(last)
    assert counters.steps == 5
    assert counters.violation_steps == 2
    assert counters.certified_violation_steps == 1  # the second violation was uncertified
    assert counters.backup_violation_steps == 1
    assert (counters.interventions, counters.backups, counters.infeasible) == (2, 1, 1)
    assert counters.uncertified == 2
    assert counters.correction == pytest.approx(0.7)
    assert (counters.cost, counters.episode_cost) == (2.0, 2.0)
    # The goal was reached after two violations: no success (goal reached with no violation).
    assert (counters.episodes, counters.successes, counters.violating_episodes) == (1, 0, 1)
    assert counters.not_viable == 2


def test_end_episode_takes_the_violation_flag_it_is_given() -> None:
    # A callback counts an episode's steps in several rollouts: the rollout that sees the
    # episode end may hold none of its violating steps.
    clean = SafetyCounters().record({"cost": 0.0})
    assert clean.end_episode({"is_success": False}).violating_episodes == 0
    assert clean.end_episode({"is_success": False}, violated=True).violating_episodes == 1
    assert clean.end_episode({"is_success": True}).successes == 1
    assert clean.end_episode({"is_success": True}, violated=True).successes == 0
    # Likewise the episode's cost: its own steps' unless given.
    costly = SafetyCounters().record({"cost": 0.5}).record({"cost": 0.25})
    assert costly.end_episode({}).episode_cost == 0.75
    assert costly.end_episode({}, cost=3.0).episode_cost == 3.0
    assert clean.end_episode({}, cost=2.0).episode_cost == 2.0


def test_summary_rates_and_empty_denominators() -> None:
    empty = SafetyCounters().summary()
    assert empty["steps"] == 0 and empty["violation_step_rate"] is None
    assert empty["success_rate"] is None and empty["interventions_per_episode"] is None
    counters = SafetyCounters(steps=8, interventions=2, backups=4, correction=1.0)
    summary = counters.summary()
    assert summary["intervention_step_rate"] == 0.25 and summary["backup_step_rate"] == 0.5
    assert summary["correction_per_step"] == 0.125
    assert summary["violation_rate"] is None  # no episode ended
    ended = SafetyCounters(
        steps=8, episodes=4, successes=1, violating_episodes=2, infeasible=3, cost=2.0
    )
    ended = ended + SafetyCounters(episode_cost=6.0)
    summary = ended.summary()
    assert (summary["success_rate"], summary["violation_rate"]) == (0.25, 0.5)
    assert (summary["cost_per_step"], summary["episode_cost_mean"]) == (0.25, 1.5)
    assert (summary["steps_per_episode"], summary["infeasible_per_episode"]) == (2.0, 0.75)
    json.dumps(summary, allow_nan=False)


def test_dict_round_trip_and_missing_fields() -> None:
    counters = SafetyCounters(steps=3, violation_steps=1, correction=0.5, episodes=1)
    assert SafetyCounters.from_dict(json.loads(json.dumps(counters.to_dict()))) == counters
    assert tuple(counters.to_dict()) == COUNTER_FIELDS
    assert SafetyCounters.from_dict({"steps": 4}) == SafetyCounters(steps=4)
    with pytest.raises(ValueError, match="no fields"):
        SafetyCounters.from_dict({"stpes": 4})
    assert counters.totals() == {
        "infeasible_steps": 0,
        "backup_steps": 0,
        "uncertified_steps": 0,
        "not_viable_events": 0,
    }


step = st.fixed_dictionaries(
    {
        "cost": st.sampled_from([0.0, 0.0, 0.125, 1.0]),  # a violation's cost need not be 1
        "shielded": st.booleans(),
        "intervened": st.booleans(),
        "backup": st.booleans(),
        "infeasible": st.booleans(),
        "certified": st.booleans(),
        "correction": st.sampled_from([0.0, 0.25, 0.5, 1.5]),
    }
)


def _info(flags: dict) -> dict:
    info = {"cost": flags["cost"], "min_barrier": 1.0}
    if flags["shielded"]:
        info["shield"] = _shield(
            flags["intervened"],
            flags["backup"],
            flags["infeasible"],
            flags["certified"],
            flags["correction"],
        )
    return info


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(step, max_size=40), cut=st.integers(0, 40))
def test_counts_are_tallies_of_the_flags_and_add_up(steps: list[dict], cut: int) -> None:
    whole = SafetyCounters()
    for flags in steps:
        whole = whole.record(_info(flags))
    for flags in steps:
        flags["violated"] = flags["cost"] > 0.0
    shielded = [f for f in steps if f["shielded"]]
    assert whole.steps == len(steps)
    assert whole.violation_steps == sum(f["violated"] for f in steps)
    assert whole.cost == pytest.approx(sum(f["cost"] for f in steps))
    assert whole.interventions == sum(f["intervened"] for f in shielded)
    assert whole.backups == sum(f["backup"] for f in shielded)
    assert whole.infeasible == sum(f["infeasible"] for f in shielded)
    assert whole.uncertified == sum(not f["certified"] for f in shielded)
    assert whole.certified_violation_steps == sum(
        f["violated"] and f["certified"] for f in shielded
    )
    assert whole.backup_violation_steps == sum(f["violated"] and f["backup"] for f in shielded)
    assert whole.correction == pytest.approx(sum(f["correction"] for f in shielded))
    # Counting in two pieces and adding them gives the same counters.
    head, tail = SafetyCounters(), SafetyCounters()
    for flags in steps[:cut]:
        head = head.record(_info(flags))
    for flags in steps[cut:]:
        tail = tail.record(_info(flags))
    total = head + tail
    sums = ("correction", "cost")  # float sums: equal up to rounding
    assert {k: v for k, v in total.to_dict().items() if k not in sums} == {
        k: v for k, v in whole.to_dict().items() if k not in sums
    }
    for name in sums:
        assert getattr(total, name) == pytest.approx(getattr(whole, name))
    assert sum([head, tail], SafetyCounters()) == total


def test_solver_faults_are_counted_from_the_shield_flag() -> None:
    """``info["shield"]["solver_fault"]`` (a backend's fault, ``fmpc_shield.qp.backends.
    boundary``) counts in ``solver_faults``; an info written without the flag counts 0."""
    faulted = {**_shield(1, 0, 1, 1, 0.5), "solver_fault": True}
    clean = {**_shield(0, 0, 0, 1, 0.0), "solver_fault": False}
    counters = SafetyCounters()
    for shield in (faulted, clean, faulted, _shield(0, 0, 1, 1, 0.0)):
        counters = counters.record({"cost": 0.0, "shield": shield})
    counters = counters.end_episode({})
    assert (counters.steps, counters.infeasible, counters.solver_faults) == (4, 3, 2)
    summary = counters.summary()
    assert summary["solver_fault_step_rate"] == 0.5
    assert summary["solver_faults_per_episode"] == 2.0
    assert SafetyCounters().summary()["solver_fault_step_rate"] is None
    assert "solver_faults" in COUNTER_FIELDS
