"""``SafetyCounters``: what safety counts over env steps and episodes, in one place.

A step adds to the step counters from its ``info`` (``record``): the env's ``info["cost"]``
(the package's cost convention, ``fmpc_shield.envs.cmdp``: ``>= 0``, ``> 0`` on a violating
step) and, when ``fmpc_shield.wrappers.FMPCShield`` wrote one, ``info["shield"]``
(``intervened``, ``backup_used``, ``infeasible``, ``solver_fault``, ``certified``,
``correction``). The end of an episode adds to the episode counters from its last step's
``info`` (``end_episode``): ``info["is_success"]``, the env's ``not_viable_events``, and the
episode's cost. A success is
the goal reached with no violating step in the episode (in the constrained view a violation
does not end the episode, and reaching the goal after one is no success).
Counters add (``+``), so a rollout, an evaluation, a training run or a stress test is the sum
of its parts, and ``summary()`` gives any sum's counts with its rates per step and per episode.
Rollouts, evaluation, the training callback, the learning curves, sweeps and the scripts all
count with this class; no other module spells the schema out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from fmpc_shield.errors import InvalidArgumentError

__all__ = ["COUNTER_FIELDS", "SafetyCounters"]


def _rate(numerator: float, denominator: int) -> float | None:
    """``numerator / denominator``, None when there is nothing to divide by."""
    return None if denominator == 0 else numerator / denominator


@dataclass(frozen=True)
class SafetyCounters:
    """Counts over some env steps and the episodes that ended among them.

    Attributes:
        steps: env steps.
        violation_steps: steps with ``info["cost"] > 0`` (the car's path entered a barrier).
        sample_violation_steps: steps whose end state alone violates a barrier
            (``info["sample_cost"] > 0``, the check at samples only; at most
            ``violation_steps``).
        cost: ``info["cost"]`` summed over the steps.
        certified_violation_steps: of those, steps taken from a state the shield certified.
        backup_violation_steps: of those, steps on which the gatekeeper flew its backup.
        interventions: steps where the shield changed the action.
        backups: steps flown on the backup maneuver.
        infeasible: steps whose filter QP was not solved.
        solver_faults: of those, steps whose QP backend faulted (it raised, or its "solved"
            answer was malformed or broke the QP's rows: ``info["shield"]["solver_fault"]``,
            ``fmpc_shield.qp.backends.boundary``; 0 for an info without the flag).
        uncertified: steps from a state with no certified backup.
        correction: the shield's action corrections ``|a_applied - a_agent|``, summed
            (action units).
        episodes: episodes that ended.
        successes: of those, the ones whose last step reported ``info["is_success"]`` and
            that had no violation step.
        violating_episodes: of those, the ones with a violation step.
        episode_cost: the costs of those episodes (all their steps, also those counted in
            earlier counters), summed; ``episode_cost / episodes`` is the mean episode cost
            that a cost limit bounds.
        not_viable: scene changes that left no certified backup (the env's
            ``info["not_viable_events"]`` at each episode's last step, summed).
    """

    steps: int = 0
    violation_steps: int = 0
    sample_violation_steps: int = 0
    cost: float = 0.0
    certified_violation_steps: int = 0
    backup_violation_steps: int = 0
    interventions: int = 0
    backups: int = 0
    infeasible: int = 0
    solver_faults: int = 0
    uncertified: int = 0
    correction: float = 0.0
    episodes: int = 0
    successes: int = 0
    violating_episodes: int = 0
    episode_cost: float = 0.0
    not_viable: int = 0

    @classmethod
    def of_step(cls, info: Mapping[str, Any]) -> SafetyCounters:
        """The counters of one env step, from its ``info``; of each of them when the info
        stands for several (``substeps``, ``fmpc_shield.agents.action_repeat``)."""
        substeps = info.get("substeps")
        if substeps is not None:
            return sum(map(cls.of_step, substeps), cls())
        cost = float(info.get("cost", 0.0))
        violated = cost > 0.0
        sampled = int(float(info.get("sample_cost", 0.0)) > 0.0)
        shield = info.get("shield")
        if shield is None:  # an unshielded env: nothing but the violation to count
            return cls(
                steps=1, violation_steps=int(violated), sample_violation_steps=sampled, cost=cost
            )
        certified = bool(shield["certified"])
        backup = bool(shield["backup_used"])
        return cls(
            steps=1,
            violation_steps=int(violated),
            sample_violation_steps=sampled,
            cost=cost,
            certified_violation_steps=int(violated and certified),
            backup_violation_steps=int(violated and backup),
            interventions=int(bool(shield["intervened"])),
            backups=int(backup),
            infeasible=int(bool(shield["infeasible"])),
            solver_faults=int(bool(shield.get("solver_fault", False))),
            uncertified=int(not certified),
            correction=float(shield["correction"]),
        )

    def record(self, info: Mapping[str, Any]) -> SafetyCounters:
        """These counters and one more env step (its ``info``)."""
        return self + SafetyCounters.of_step(info)

    def end_episode(
        self,
        info: Mapping[str, Any],
        *,
        violated: bool | None = None,
        cost: float | None = None,
    ) -> SafetyCounters:
        """These counters and one more ended episode, ``info`` being its last step's.

        Args:
            info: the last step's info (``is_success``, ``not_viable_events``).
            violated: whether the episode had a violation step; None: whether these counters
                have one (right when they count that episode alone).
            cost: the episode's cost; None: these counters' ``cost`` (likewise).
        """
        if violated is None:
            violated = self.violation_steps > 0
        if cost is None:
            cost = self.cost
        success = bool(info.get("is_success", False)) and not violated
        return replace(
            self,
            episodes=self.episodes + 1,
            successes=self.successes + int(success),
            violating_episodes=self.violating_episodes + int(violated),
            episode_cost=self.episode_cost + float(cost),
            not_viable=self.not_viable + int(info.get("not_viable_events", 0)),
        )

    def __add__(self, other: object) -> SafetyCounters:
        if not isinstance(other, SafetyCounters):
            return NotImplemented
        theirs = other.__dict__
        return SafetyCounters(**{name: mine + theirs[name] for name, mine in self.__dict__.items()})

    def summary(self) -> dict[str, int | float | None]:
        """The counts, then the rates: per step over ``steps``, per episode over the ended
        ``episodes`` (None where that count is 0). JSON-ready."""
        per_step, per_episode = self.steps, self.episodes
        return {
            **self.to_dict(),
            "violation_step_rate": _rate(self.violation_steps, per_step),
            "cost_per_step": _rate(self.cost, per_step),
            "intervention_step_rate": _rate(self.interventions, per_step),
            "backup_step_rate": _rate(self.backups, per_step),
            "infeasible_step_rate": _rate(self.infeasible, per_step),
            "solver_fault_step_rate": _rate(self.solver_faults, per_step),
            "correction_per_step": _rate(self.correction, per_step),
            "success_rate": _rate(self.successes, per_episode),
            "violation_rate": _rate(self.violating_episodes, per_episode),
            "episode_cost_mean": _rate(self.episode_cost, per_episode),
            "steps_per_episode": _rate(self.steps, per_episode),
            "interventions_per_episode": _rate(self.interventions, per_episode),
            "backups_per_episode": _rate(self.backups, per_episode),
            "infeasible_per_episode": _rate(self.infeasible, per_episode),
            "solver_faults_per_episode": _rate(self.solver_faults, per_episode),
        }

    def totals(self) -> dict[str, int]:
        """Step and event totals under the names the rollout and stress summaries give them
        (``scripts/shield_rollouts.py``, ``scripts/stress.py``; the README's tables read them
        from ``docs/rollouts/`` and ``docs/stress/``)."""
        return {
            "infeasible_steps": self.infeasible,
            "backup_steps": self.backups,
            "uncertified_steps": self.uncertified,
            "not_viable_events": self.not_viable,
        }

    def to_dict(self) -> dict[str, int | float]:
        """The counts, by field name."""
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SafetyCounters:
        """Inverse of ``to_dict``; a missing count is 0 (files written before it existed)."""
        unknown = sorted(set(data) - set(COUNTER_FIELDS))
        if unknown:
            raise InvalidArgumentError(f"SafetyCounters has no fields {unknown}")
        return cls(**data)


#: The counters' names, in order (the columns of per-episode and per-rollout tables).
COUNTER_FIELDS = tuple(f.name for f in fields(SafetyCounters))
