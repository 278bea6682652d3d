"""The bench's report as Markdown (``scripts/bench.py`` writes it as ``bench.md``).

Only figures of the run that wrote it: the run (date, commit, command), the machine and its
load, and every section of ``bench.json``; the hand-written reading of a run lives in the docs
(``docs/results/speed.md``), naming the run it read.
"""

from __future__ import annotations

from typing import Any

#: The rows of the stage table: ``bench_steps.breakdown``'s keys.
STAGE_LABELS = {
    "safe_set_ms": "input set, pruning distance, safe set (Section III)",
    "prune_ms": "exact row pruning",
    "build_ms": "the step's QP data (objective terms)",
    "solve_ms": "backend: condensed form, DAQP, answer check, plan",
    "map_ms": "mapping back (psi^-1, clip)",
    "filter_ms": "filter call (FMPCCBF.filter_unchecked)",
    "certificate_ms": "certificate (gatekeeper) and shield overhead",
    "step_ms": "**full Shield.step**",
    "step_cpu_ms": "full Shield.step, the thread's CPU time",
}
WORKLOADS = ("paper", "env", "quadrotor")


def header(r: dict[str, Any]) -> str:
    """Which run, on what, under what load, in which mode."""
    m, run = r["machine"], r.get("run", {})
    load = ", ".join(f"{v:.2f}" for v in m["load_average_start"])
    load_end = ", ".join(f"{v:.2f}" for v in m["load_average_end"])
    commit = run.get("commit") or "unknown"
    text = (
        f"Run: {run.get('date_utc', 'unknown date')} (UTC), commit {commit}, "
        f"`{run.get('command', 'scripts/bench.py')}`. Machine: {m['cpu_model']}, {m['cores']} "
        f"cores; Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}, daqp "
        f"{m['daqp']}; load average {load} at the start, {load_end} at the end. Mode: "
        f"{r['mode']}; {r['wall_s']:.0f} s."
    )
    p = r.get("protocol")
    if p:
        pin = (
            f"each pinned to CPU {p['pin_cpu']} with `taskset`"
            if p["pinned"]
            else "not pinned" + (" (no `taskset` here)" if p["pin_cpu"] is not None else "")
        )
        ls = ", ".join(f"{v:.2f}" for v in p["load_average_start"])
        le = ", ".join(f"{v:.2f}" for v in p["load_average_end"])
        text += (
            f"\n\nProtocol: every figure is the median over {p['processes']} fresh processes "
            f"of the whole bench, run one after another, {pin}; load average {ls} before the "
            f"first, {le} after the last; the targets give the spread (min-max) beside the "
            f"median. Each process's own load and wall time: `bench.json`, `protocol`."
        )
    return text


def floor_section(r: dict[str, Any]) -> list[str]:
    """The step beside DAQP alone on its captured QPs, and the calls a step makes."""
    lines = [
        "",
        "## The floor: DAQP alone on the step's own QPs (ms)",
        "",
        "Every `daqp.solve` call of a replay captured (arguments, settings and warm-start "
        "options as the backend passed them), then timed alone on copies, passes interleaved "
        "with timed replays of the steps; per step the median of the passes (a step's floor: "
        "the sum of its calls).",
        "",
        "| workload | steps | DAQP calls / step | rows of DAQP's A (median) | step mean "
        "| step median | DAQP mean | DAQP median | mean ratio | median ratio "
        "| above the floor (mean) | replays differing |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in WORKLOADS:
        f = r["floor"][name]
        lines.append(
            f"| {name} | {f['steps']} | {f['daqp_calls_per_step']:.2f} | "
            f"{fmt(f['qp_dense_rows_median'], 0)} | {fmt(f['step_ms']['mean'])} | "
            f"{fmt(f['step_ms']['median'])} | {fmt(f['daqp_ms']['mean'])} | "
            f"{fmt(f['daqp_ms']['median'])} | **{fmt(f['mean_ratio'], 2)}x** | "
            f"{fmt(f['median_ratio'], 2)}x | {fmt(f['above_floor_ms_mean'])} | "
            f"{f['replay_mismatches']} |"
        )
    lines += [
        "",
        "Function calls per `Shield.step` (cProfile over a replay):",
        "",
        "| workload | calls | Python functions | builtins | primitive | numba callbacks "
        "(`_numba_unpickle`) | into numba's Python |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in WORKLOADS:
        c = r["calls"][name]
        lines.append(
            f"| {name} | {c['calls_per_step']:.0f} | {c['python_calls_per_step']:.0f} | "
            f"{c['builtin_calls_per_step']:.0f} | {c['primitive_calls_per_step']:.0f} | "
            f"{c['numba_unpickle_per_step']:.1f} | {c['numba_python_calls_per_step']:.1f} |"
        )
    return lines


def fmt(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown(r: dict[str, Any]) -> str:
    """The report of one run (or of the median of a run's processes) as Markdown: only what
    the run measured, no reading of it (that is in ``docs/results/speed.md``)."""
    lines = ["# fmpc-shield benchmark", "", header(r), "", "## Targets", ""]
    spread = r.get("protocol", {}).get("spread", {})
    for key, t in r["targets"].items():
        box = {True: "x", False: " ", None: " "}[t["met"]]
        value = "not measured" if t["value"] is None else fmt(t["value"])
        if key in spread and t["value"] is not None:
            lo, hi = spread[key]["min"], spread[key]["max"]
            value += f" ({fmt(lo)}-{fmt(hi)} over the processes)"
        lines.append(f"- [{box}] {t['text']} {t['sense']} {t['bound']:g}: {value}")
    lines += ["", "## A shield step, stage by stage (median / p95 ms over the recorded steps)", ""]
    lines += ["| stage | paper loop | env scenes | quadrotor scenes |", "|---|---:|---:|---:|"]
    for key, label in STAGE_LABELS.items():
        cells = [r[w]["stages"][key] for w in WORKLOADS]
        lines.append(
            f"| {label} | "
            + " | ".join(f"{fmt(c['median'])} / {fmt(c['p95'])}" for c in cells)
            + " |"
        )
    for name in WORKLOADS:
        w = r[name]
        lines.append(
            f"\n{name}: {w['steps']} steps, {w['passes']} replays; QP rows median "
            f"{fmt(w['qp_rows']['median'], 0)}, DAQP iterations median "
            f"{fmt(w['iterations']['median'], 0)}; {w['infeasible_steps']} steps with an "
            f"infeasible QP (median {fmt(w['infeasible_step_ms']['median'])} ms); mean step "
            f"{fmt(w['step_ms_mean'])} ms; statuses {w['statuses']}."
        )
    lines += floor_section(r)
    c = r["certificate"]
    lines += [
        "",
        "## The certificate's cost (env scenes, the same recorded steps)",
        "",
        f"Committed trajectories (the car's default, `BackupArcs`): step median "
        f"{fmt(c['step_ms'])} ms, certificate {fmt(c['certificate_ms'])} ms "
        f"({100 * c['share']:.0f}% of the step); the one-step gate of two rings "
        f'(`backup="circles"`): {fmt(c["step_ms_one_step"])} ms, certificate '
        f"{fmt(c['certificate_ms_one_step'])} ms ({100 * c['share_one_step']:.0f}%); ratio "
        f"**{c['ratio']:.2f}x**.",
    ]
    g = r.get("polygons")
    if g is not None:
        lines += [
            "",
            "## Polygons (car scenes, half the obstacles polygons and boxes)",
            "",
            f"{g['episodes']} scenes ({g['static_polygons']} static polygons; {g['left_out']} "
            f"left out, their twin refused), {g['steps']['polygons']} steps: step median "
            f"{fmt(g['step_ms_polygons'])} ms with the polygons, {fmt(g['step_ms_ellipses'])} "
            f"ms with each replaced by its bounding ellipse; ratio **{g['ratio']:.2f}x** "
            f"(per pass {', '.join(f'{x:.2f}' for x in g['ratio_per_pass'])}).",
        ]
    pp = r["pipeline"]
    lines += [
        "",
        "## The paper's pipeline on the paper loop's states",
        "",
        f"Every row, the row-form QP rebuilt, ECOS via qpsolvers, no certificate: median "
        f"{fmt(pp['step_ms']['median'])} ms, **{r['pipeline_ratio']:.1f}x** the shield's step; "
        f"counting only the time inside `ecos.solve` {fmt(pp['ecos_only_step_ms']['median'])} "
        f"ms, {r['pipeline_ratio_ecos_only']:.1f}x.",
        "",
        "## Backends on identical QPs (reference: quadprog on the condensed form)",
        "",
    ]
    for name, table in r["solvers"].items():
        lines += [
            f"{name}: {table['qps']} QPs ({table['infeasible_qps']} infeasible by tight PIQP).",
            "",
            "| backend | median ms | p95 ms | infeasible QPs ms | max rel. objective diff | "
            "max abs v0 diff | solved | verdicts differing |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for cand, row in table.items():
            if not isinstance(row, dict):
                continue
            obj, v0 = row.get("max_rel_objective_diff"), row.get("max_v0_diff")
            lines.append(
                f"| {cand} | {fmt(row['median_ms'])} | {fmt(row['p95_ms'])} | "
                f"{fmt(row['median_ms_infeasible'])} | "
                f"{'n/a' if obj is None else f'{obj:.1e}'} | {'n/a' if v0 is None else f'{v0:.1e}'}"
                f" | {row.get('solved', '')} | {row.get('verdicts_differing', '')} |"
            )
        lines.append("")
    Ns = sorted({c["N"] for c in r["scaling"]})
    Bs = sorted({c["barriers"] for c in r["scaling"]})
    cell = {(c["N"], c["barriers"]): c for c in r["scaling"]}
    ex, ex_all = r["exponents"], r["exponents_all_N"]
    lines += [
        "## Scaling (median Shield.step ms, paper loop in scenes of random circles; QP rows)",
        "",
        "| N \\ circles | " + " | ".join(map(str, Bs)) + " |",
        "|---|" + "---:|" * len(Bs),
    ]
    for N in Ns:
        lines.append(
            f"| {N} | "
            + " | ".join(
                f"{cell[N, B]['step_ms']:.2f} ({cell[N, B]['qp_rows_median']:.0f})" for B in Bs
            )
            + " |"
        )
    env, ppo, jit = r["env_rate"], r["ppo"], r["jit"]
    lines += [
        "",
        f"Fitted exponents (step ~ N^a barriers^b), N <= 50: a = {ex['N']:.2f}, b = "
        f"{ex['barriers']:.2f}; with every N: a = {ex_all['N']:.2f}, b = {ex_all['barriers']:.2f}.",
        "",
        "## Throughput (one process, interleaved)",
        "",
        f"- env: bare {env['bare']:.0f} steps/s, shielded {env['shielded']:.0f} steps/s "
        f"(ratio {env['ratio']:.2f}); per second of the thread's CPU time: bare "
        f"{env['bare_cpu']:.0f}, shielded {env['shielded_cpu']:.0f} (ratio {env['ratio_cpu']:.2f})",
        f"- PPO (TrainConfig defaults, n_steps {ppo['n_steps']}, {ppo['rounds']} rollouts "
        f"each): unshielded {ppo['unshielded']:.0f}, shielded {ppo['shielded']:.0f} env steps/s "
        f"(ratio {ppo['ratio']:.2f})",
        "",
        "## Import and JIT (fresh interpreters, s)",
        "",
        f"Measured by `{jit.get('method', 'bench_throughput.jit_times')}`"
        + (f" on the {jit['platform']}'s shielded env." if "platform" in jit else "."),
        "",
        f"- numba's import: {jit['numba_import']['import_s']:.2f}",
    ]
    labels = (
        ("cold_cache", "empty cache (tiered: the kernels run as Python while a server compiles)"),
        ("warm_cache", "warm cache (the one the server filled)"),
        ("cold_compiling", "empty cache, compiling in the process (FMPC_SHIELD_JIT=compile)"),
    )
    for key, label in labels:
        if key not in jit:  # a report of a bench before the tiered mode
            continue
        j = jit[key]
        if j is None:
            lines.append(f"- {label}: not measured (`--quick` or `--no-jit`)")
            continue
        line = (
            f"- {label}: import {j['import_s']:.2f}, first step {j['first_step_s']:.2f}, "
            f"second step {1e3 * j['second_step_s']:.2f} ms, process {j['process_s']:.2f}"
        )
        if "kernels_compiled" in j:
            line += (
                f"; {j['kernels_compiled']:.0f} kernels and {j['internals_compiled']:.0f} of "
                f"numba's library functions compiled in {j['compile_s']:.2f}"
            )
        if j.get("server_s") is not None:
            line += f"; its compile server done {j['server_s']:.2f} after the start"
        lines.append(line)
        if j.get("log"):
            lines.append(f"  (its log: {j['log'][0]})")
    lines.append("")
    return "\n".join(lines)
