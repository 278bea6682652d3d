"""Bar chart of violation and backup rates from several ``shield_rollouts.py`` summaries.

    python scripts/plot_rollouts.py --out docs/rollouts.png DIR1/summary.json DIR2/summary.json ...

Each summary becomes one bar group, labelled by its shield setting and scene
(static, or moving + appearing barriers). Summaries written before the scripts shared one
``--shield`` vocabulary name the FMPC-CBF shield ``on``; they read as ``fmpc_cbf``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
import numpy as np
from cli_checks import InputError, input_file, output_file, read_json

#: Readable shield names (``on``: the FMPC-CBF shield in summaries written before).
SHIELD_LABELS = {"off": "no shield", "fmpc_cbf": "FMPC-CBF", "on": "FMPC-CBF", "ecbf": "ECBF"}
#: The keys of a ``shield_rollouts.py`` summary that the chart reads.
KEYS = ("shield", "certify", "moving", "appear", "episodes", "violation_rate",
        "backup_step_fraction")  # fmt: skip


def read_summary(path: Path) -> dict:
    """A ``shield_rollouts.py`` summary, ``InputError`` naming the file unless it is one."""
    summary = read_json(path, "the summary", keys=KEYS)
    if summary["shield"] not in SHIELD_LABELS:
        raise InputError(
            f"the summary {str(path)!r} names the shield {summary['shield']!r}; the chart knows "
            f"{sorted(SHIELD_LABELS)}"
        )
    return summary


def label(summary: dict) -> str:
    shield = SHIELD_LABELS[summary["shield"]]
    if summary["shield"] != "off":
        shield += "\n+ certificate" if summary["certify"] else "\nalone"
        if summary.get("filter_weights") == "paper":  # older summaries name no weights
            shield += ", paper weights"
    scene = "moving/appearing" if summary["moving"] or summary["appear"] else "static"
    return f"{shield}\n{scene}"


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out", type=output_file(".png", ".svg", ".pdf"), required=True, help="the figure to write"
    )  # fmt: skip)
    p.add_argument(
        "summaries", type=input_file, nargs="+", help="shield_rollouts.py's summary.json files"
    )
    args = p.parse_args(argv)
    try:
        runs = [read_summary(path) for path in args.summaries]
    except InputError as exc:
        p.error(str(exc))
    x = np.arange(len(runs))
    fig, ax = plt.subplots(figsize=(max(9.0, 1.5 * len(runs)), 3.9), dpi=100)
    viol = [100 * r["violation_rate"] for r in runs]
    backup = [100 * r["backup_step_fraction"] for r in runs]
    b1 = ax.bar(x - 0.2, viol, 0.4, label="episodes with a violation (%)", color="tab:red")
    b2 = ax.bar(x + 0.2, backup, 0.4, label="steps on a backup circle (%)", color="tab:blue")
    ax.bar_label(b1, fmt="%.1f", fontsize=8)
    ax.bar_label(b2, fmt="%.1f", fontsize=8)
    ax.set_xticks(x, [label(r) for r in runs], fontsize=8)
    ax.set_ylim(0, 130)
    ax.set_ylabel("share (%)")
    ax.set_xlabel("shield and scene")
    n = runs[0]["episodes"]
    ax.set_title(f"Uniformly random actions, {n} seeds per bar", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", ncols=2, frameon=False)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    print(f"wrote {args.out}")
    return args.out


if __name__ == "__main__":
    main()
