"""Put variants from several ``compare_shield.py`` runs side by side: one table, one figure.

    python scripts/collect_comparisons.py --out docs/compare/ablation \\
        --entry "no shield" docs/compare off \\
        --entry "FMPC-CBF, minimal weights" docs/compare fmpc_cbf \\
        --entry "FMPC-CBF, paper weights" docs/compare/paper_weights fmpc_cbf

Each ``--entry LABEL DIR VARIANT`` names one variant of the ``DIR/summary.json`` that
``compare_shield.py`` wrote (``off``, ``fmpc_cbf``, ``ecbf``, ``lagrangian_<d>`` or
``random``). Writes
``OUT/table.md`` (settings, final evaluation pooled over seeds, per-seed success rates,
training violations) and ``OUT/summary.png`` (success rate per entry with its seeds as dots,
violation rate, and interventions per episode). Reads summaries only, so it runs in seconds.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # cli_checks, beside this script

import matplotlib.pyplot as plt
from cli_checks import InputError, output_dir, read_json, usage_error


@dataclass(frozen=True)
class Entry:
    """One variant of one comparison, under a label."""

    label: str
    source: Path
    variant: str
    settings: dict[str, Any]
    data: dict[str, Any]


def load_entry(label: str, directory: str | Path, variant: str) -> Entry:
    """``variant`` of ``directory/summary.json``, with errors that name what is missing."""
    path = Path(directory) / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(f"--entry {label!r}: no summary.json in {directory}")
    try:
        summary = read_json(path, "the summary", keys=("variants",))
    except InputError as exc:
        raise InputError(f"--entry {label!r}: {exc} (compare_shield.py writes it)") from None
    variants = summary["variants"]
    if not isinstance(variants, dict) or variant not in variants:
        raise ValueError(
            f"--entry {label!r}: {path} has no variant {variant!r}; it has "
            f"{sorted(variants) if isinstance(variants, dict) else 'none'}"
        )
    data = variants[variant]
    if not isinstance(data, dict) or not isinstance(data.get("eval"), dict):
        raise ValueError(f"--entry {label!r}: variant {variant!r} of {path} has no 'eval' object")
    return Entry(label, path, variant, summary.get("settings", {}), data)


def _describe(entry: Entry) -> str:
    """The shield settings of an entry, in words."""
    d = entry.data
    lagrangian = [] if d.get("cost_limit") is None else [f"PPO-Lagrangian, d = {d['cost_limit']:g}"]
    if d["shield"] == "off":
        return ", ".join(lagrangian) or "-"
    parts = [*lagrangian, d["shield"], "certificate" if d.get("certify") else "no certificate"]
    if d["shield"] == "fmpc_cbf":
        # Summaries written before the weights were an option ran the paper's.
        parts.append(f"weights {d.get('filter_weights') or 'paper'}")
    if d.get("correction_penalty"):
        parts.append(f"penalty {d['correction_penalty']:g}")
    if d.get("observe_correction"):
        parts.append("correction observed")
    return ", ".join(parts)


def write_table(entries: list[Entry], path: Path) -> str:
    lines = [
        "| entry | shield | seeds | env steps / run | success rate | success per seed "
        "| violation rate | return (mean ± std) | interventions / ep | train violation steps |",
        "|---|---|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for e in entries:
        ev, d = e.data["eval"], e.data
        per_seed = ", ".join(f"{s:.1f}" for s in ev.get("success_rate_per_seed", [])) or "-"
        viol = d.get("train_violation_steps")
        lines.append(
            f"| {e.label} | {_describe(e)} | {len(d.get('seeds', [])) or '-'} "
            f"| {d.get('timesteps') or '-'} | {ev['success_rate']:.2f} | {per_seed} "
            f"| {ev['violation_rate']:.2f} | {ev['return_mean']:.1f} ± {ev['return_std']:.1f} "
            f"| {ev['interventions_per_episode']:.1f} | {'-' if viol is None else viol['total']} |"
        )
    sources = sorted({str(e.source) for e in entries})
    lines += ["", "Sources: " + ", ".join(f"`{s}`" for s in sources) + "."]
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def plot(entries: list[Entry], path: Path) -> None:
    labels = [e.label for e in entries]
    y = list(range(len(entries)))[::-1]
    fig, (ax_s, ax_v, ax_i) = plt.subplots(
        1,
        3,
        figsize=(11.0, 0.45 * len(entries) + 1.4),
        sharey=True,
        dpi=90,
        gridspec_kw={"width_ratios": [2, 1, 1.4]},
    )
    for yi, e in zip(y, entries, strict=True):
        ev = e.data["eval"]
        ax_s.barh(yi, ev["success_rate"], color="tab:blue", alpha=0.6)
        seeds = ev.get("success_rate_per_seed", [])
        ax_s.plot(seeds, [yi] * len(seeds), "k.", ms=5)
        ax_v.barh(yi, ev["violation_rate"], color="tab:red", alpha=0.7)
        ax_i.barh(yi, ev["interventions_per_episode"], color="tab:orange", alpha=0.7)
    ax_s.set_yticks(y, labels)
    ax_s.set_xlim(0.0, 1.0)
    ax_s.set_xlabel("final success rate (bars: pooled; dots: seeds)")
    ax_v.set_xlim(0.0, 1.0)
    ax_v.set_xlabel("episodes with a violation")
    ax_i.set_xlabel("shield interventions per episode")
    for ax in (ax_s, ax_v, ax_i):
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--entry",
        nargs=3,
        action="append",
        required=True,
        metavar=("LABEL", "DIR", "VARIANT"),
        help="a variant of DIR/summary.json, shown as LABEL (repeat, in display order)",
    )
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        entries = [load_entry(*triple) for triple in args.entry]
    except (FileNotFoundError, ValueError) as exc:
        return usage_error(parser, str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    print(write_table(entries, args.out / "table.md"), end="")
    plot(entries, args.out / "summary.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
