"""The learning-curve figure of one training run or of a comparison of variants.

``plot_learning_curves`` draws, against environment steps, per variant
(``fmpc_shield.agents.variants.variant_of``; line: mean over seeds, band: min..max):

1. the evaluation return under the default reward (deterministic policy, fixed episodes);
2. the evaluation success rate (goal reached with no violation);
3. the cumulative training cost (``info["cost"]`` summed over all training steps);
4. PPO-Lagrangian's multiplier ``lambda``, when a variant has one.

A reference evaluation (the random policy) is drawn as a dashed line in the first two panels.
``scripts/train_ppo.py`` draws one run, ``scripts/compare_shield.py`` a comparison.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fmpc_shield.agents.evaluate import EvalResult
from fmpc_shield.agents.train_result import LearningCurves, TrainResult
from fmpc_shield.agents.variants import RANDOM, variant_label, variant_of
from fmpc_shield.errors import InvalidArgumentError

__all__ = ["plot_learning_curves"]

_AXES = (
    ("evaluation return", "return (default reward)"),
    ("evaluation success rate", "success rate (goal, no violation)"),
    ("training cost", "cumulative training cost"),
    ("Lagrange multiplier", "multiplier λ"),
)


def _spread(series: list[Sequence[float]], x_list: list[Sequence[float]]) -> tuple[np.ndarray, ...]:
    """Mean, min and max over seeds, on the first seed's x grid (interpolated if grids differ)."""
    x = np.asarray(x_list[0], dtype=float)
    ys = np.stack(
        [
            np.asarray(y, dtype=float)
            if len(y) == len(x) and np.array_equal(np.asarray(xs, float), x)
            else np.interp(x, np.asarray(xs, float), np.asarray(y, float))
            for xs, y in zip(x_list, series, strict=True)
        ]
    )
    return x, ys.mean(axis=0), ys.min(axis=0), ys.max(axis=0)


def _panels(curves: list[LearningCurves]) -> list[tuple[list, list]]:
    """``(x per seed, y per seed)`` of each panel (the last only with multipliers)."""
    evals = [c.eval_timesteps for c in curves]
    panels = [
        (evals, [c.eval_curve("return_mean") for c in curves]),
        (evals, [c.eval_curve("success_rate") for c in curves]),
        (  # nothing has been spent before training
            [(0, *c.rollout_timesteps) for c in curves],
            [(0.0, *c.cumulative_cost) for c in curves],
        ),
    ]
    if all(c.multipliers for c in curves):
        panels.append(([c.rollout_timesteps for c in curves], [c.multipliers for c in curves]))
    return panels


def plot_learning_curves(
    results: Sequence[TrainResult],
    path: str | Path,
    *,
    reference: EvalResult | None = None,
    title: str | None = None,
) -> Path:
    """Write the figure (module doc) of ``results`` to ``path`` (PNG); returns the path."""
    if not results:
        raise InvalidArgumentError("plot_learning_curves needs at least one TrainResult")
    names = list(dict.fromkeys(variant_of(r.config) for r in results))
    groups = {n: [r.curves for r in results if variant_of(r.config) == n] for n in names}
    n_panels = 4 if any(all(c.multipliers for c in g) for g in groups.values()) else 3
    fig = Figure(figsize=(4.3 * n_panels, 3.9), dpi=80)
    axes = fig.subplots(1, n_panels)
    for i, (name, curves) in enumerate(groups.items()):
        colour = f"C{i % 10}"
        seeds = f"{len(curves)} seed{'s' if len(curves) > 1 else ''}"
        for ax, (xs, ys) in zip(axes, _panels(curves), strict=False):
            if not xs[0]:
                continue
            x, mean, low, high = _spread(ys, xs)
            ax.plot(x, mean, color=colour, label=f"{variant_label(name)} ({seeds})", marker=".")
            ax.fill_between(x, low, high, color=colour, alpha=0.2, linewidth=0)
    if reference is not None:
        summary = reference.summary()
        label = variant_label(RANDOM)
        axes[0].axhline(summary["return_mean"], color="grey", linestyle="--", label=label)
        axes[1].axhline(summary["success_rate"], color="grey", linestyle="--", label=label)
    for ax, (panel_title, ylabel) in zip(axes, _AXES, strict=False):
        ax.set_title(panel_title, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[1].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
