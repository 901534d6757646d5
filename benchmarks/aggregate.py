"""Turn a folder of runs (their summary.json files, and TensorBoard scalars for curves) into the paper's tables and
figures: Markdown and CSV tables and matplotlib PNGs, with the paper's published numbers beside ours.

    python benchmarks/aggregate.py --runs-dir runs/sweeps/cwm                  # writes runs/sweeps/cwm/aggregate/
    python benchmarks/aggregate.py --runs-dir runs/sweeps --output-dir results # every sweep at once

What it writes (only the sections whose runs it finds), all described in docs/sweeps.md:
- results.md: every table below, with the statistic named in each header
- cwm.csv, cwm_hits_vs_horizon.png: per dataset and horizon, Hits@1 and MRR, mean +- SEM over seeds, PLSM vs baseline
- {script}.csv, {script}_curves.png for tdmpc_plsm / repo_plsm / tdmpc2_plsm: final eval return, mean +- 95% CI (Student t) per
  task, and eval return against env steps with a shaded 95% CI
- atari_per_game.csv, atari_aggregate.csv, atari_hns_difference.png, atari_rliable.png: raw and human-normalized
  scores per game; mean, median, IQM and optimality gap of HNS with stratified-bootstrap 95% CIs and the probability
  of improvement of SPR+PLSM over SPR, from rliable (Agarwal et al. 2021)
"""

import csv
import json
import math
import statistics
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import tyro
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
PAPER_FILE = ROOT / "benchmarks" / "paper_results.json"
DMC_SCRIPTS = {
    "tdmpc_plsm.py": ("TD-MPC", "TD-MPC+PLSM"),
    "repo_plsm.py": ("RePo", "RePo+PLSM"),
    "tdmpc2_plsm.py": ("TD-MPC2", "TD-MPC2+PLSM"),
}
CWM_FAMILY = {"cwm": "flat", "plsm": "flat", "cswm": "slots", "cswm-plsm": "slots", "hybrid": "hybrid"}
CWM_LABEL = {"flat": "CWM / PLSM", "slots": "C-SWM / C-SWM+PLSM", "hybrid": "hybrid"}


@dataclass
class Args:
    runs_dir: tuple[str, ...] = ("runs/sweeps",)
    """folders searched recursively for summary.json (one or more)"""
    output_dir: str | None = None
    """where the tables and plots go (default: {first runs dir}/aggregate)"""
    paper: bool = True
    """add the paper's published numbers (from --paper-file) as columns"""
    paper_file: str = str(PAPER_FILE)
    """the JSON file of published numbers and their sources"""
    curves: Literal["auto", "tensorboard", "summary"] = "auto"
    """where learning curves come from: TensorBoard's eval/episodic_return, the summary's eval_curve, or auto (TensorBoard
    when a run folder has event files, else the summary)"""
    rliable: bool = True
    """compute the Atari aggregates with rliable (--no-rliable skips them when rliable is not installed)"""
    reps: int = 2000
    """bootstrap replications of rliable's stratified bootstrap (rliable's own default is 50000)"""
    seed: int = 0
    """seed of the bootstrap"""


# ---------------------------------------------------------------- statistics
def mean_sem(xs) -> tuple[float, float]:
    """The mean and the standard error of the mean (sample std, ddof 1, over sqrt(n)); SEM is nan for one value."""
    xs = [float(x) for x in xs]
    if not xs:
        return math.nan, math.nan
    return statistics.fmean(xs), (statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else math.nan)


def mean_ci(xs, level: float = 0.95) -> tuple[float, float]:
    """The mean and the half-width of its Student-t confidence interval; nan for one value."""
    m, sem = mean_sem(xs)
    if len(xs) < 2:
        return m, math.nan
    return m, float(stats.t.ppf((1 + level) / 2, len(xs) - 1)) * sem


def fmt(m: float, pm: float = math.nan, digits: int = 2) -> str:
    if m is None or math.isnan(m):
        return "—"
    return f"{m:.{digits}f}" if math.isnan(pm) else f"{m:.{digits}f} ± {pm:.{digits}f}"


def num(x) -> str:
    """A CSV cell: full precision, empty for missing."""
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else repr(float(x)) if isinstance(x, float) else str(x)


# ---------------------------------------------------------------- reading runs
def load_runs(dirs) -> list[dict]:
    """Every summary.json under the folders, with its folder as '_path'; duplicates of one (script, label, variant,
    seed) keep the first in path order, with a warning."""
    runs, seen = [], {}
    for d in dirs:
        for path in sorted(Path(d).rglob("summary.json")):
            try:
                s = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                print(f"aggregate.py: warning: skipping {path}: {e}", file=sys.stderr)
                continue
            if not isinstance(s, dict) or not {"script", "env", "seed", "plsm"} <= s.keys():
                print(f"aggregate.py: warning: skipping {path}: not a run summary", file=sys.stderr)
                continue
            s["_path"] = path.parent
            key = (s["script"], *group_key(s), bool(s["plsm"]), s["seed"])
            if key in seen:
                print(
                    f"aggregate.py: warning: {path.parent} repeats {seen[key]} (same script, env, variant and seed); "
                    "using the first; aggregate one sweep at a time",
                    file=sys.stderr,
                )
                continue
            seen[key] = path.parent
            runs.append(s)
    return runs


def group_key(s: dict) -> tuple[str, str]:
    """(row label, family): the dataset (with its object count for grid worlds) and the CWM model family."""
    if s["script"] != "cwm_plsm.py":
        return canonical_env(s["script"], s["env"]), ""
    args = s.get("args", {})
    label = f"{s['env']} {args['num_objects']}" if s["env"] in ("shapes", "cubes") and "num_objects" in args else s["env"]
    model = s.get("model", "plsm" if s["plsm"] else "cwm")
    return label, CWM_FAMILY.get(model, model)


def canonical_env(script: str, env: str) -> str:
    if script == "spr_plsm.py":
        return env.removeprefix("ALE/").removesuffix("-v5")
    if script in DMC_SCRIPTS and "-" in env:  # finger-turn-hard -> finger-turn_hard, cup-catch stays
        domain, task = env.split("-", 1)
        return f"{domain}-{task.replace('-', '_')}"
    return env


def eval_sets(s: dict) -> dict:
    """The summary's evaluations keyed by name (eval, eval_objects_3, eval_noise_0.1, ...), each {horizon: metrics}."""
    return {
        k: v
        for k, v in s.items()
        if k.startswith("eval") and isinstance(v, dict) and all(isinstance(m, dict) and "hits_at_1" in m for m in v.values())
    }


def read_curve(s: dict, source: str) -> list[tuple[float, float]]:
    """[(global_step, eval return)] of one run: TensorBoard's eval/episodic_return (the mean per step), or the summary's
    eval_curve."""
    path = s["_path"]
    if source in ("auto", "tensorboard") and any(path.glob("events.out.tfevents.*")):
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        if "eval/episodic_return" in acc.Tags()["scalars"]:
            by_step = defaultdict(list)
            for e in acc.Scalars("eval/episodic_return"):
                by_step[e.step].append(e.value)
            return [(float(k), statistics.fmean(v)) for k, v in sorted(by_step.items())]
        if source == "tensorboard":
            return []
    elif source == "tensorboard":
        return []
    return [(float(step), float(ret)) for step, ret in s.get("eval_curve", [])]


def band(curves: list[list[tuple[float, float]]], level: float = 0.95):
    """Steps, mean and CI half-width over seeds, interpolated onto the union of their steps within the range all cover."""
    curves = [c for c in curves if c]
    if not curves:
        return None
    lo, hi = max(c[0][0] for c in curves), min(c[-1][0] for c in curves)
    grid = sorted({x for c in curves for x, _ in c if lo <= x <= hi})
    ys = np.array([np.interp(grid, [x for x, _ in c], [y for _, y in c]) for c in curves])
    means, half = zip(*(mean_ci(ys[:, j], level) for j in range(len(grid)))) if grid else ((), ())
    return np.array(grid), np.array(means), np.nan_to_num(np.array(half, dtype=float))


# ---------------------------------------------------------------- tables
def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]) + "\n"


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[num(c) for c in r] for r in rows])


def cwm_section(runs, paper, out: Path) -> str:
    by = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))  # (label, family, eval) -> plsm -> horizon -> runs
    for s in runs:
        label, family = group_key(s)
        for name, res in eval_sets(s).items():
            for h, m in res.items():
                by[(label, family, name)][bool(s["plsm"])][int(h)].append(m)
    slots = paper.get("cwm_slots") if paper else None
    has_paper = slots is not None and any(
        lab == f"{slots['dataset']} {slots['num_objects']}" and fam == "slots" for lab, fam, _ in by
    )
    header = [
        "dataset",
        "model",
        "eval",
        "H",
        "PLSM Hits@1 (%)",
        "baseline Hits@1 (%)",
        "PLSM MRR (%)",
        "baseline MRR (%)",
        "seeds PLSM / baseline",
    ]
    if has_paper:
        header += ["paper PLSM Hits@1 (%)", "paper baseline Hits@1 (%)"]
    csv_header = (
        ["dataset", "family", "eval", "horizon"]
        + [f"{v}_{m}_{s}" for v in ("plsm", "baseline") for m in ("hits_at_1", "mrr") for s in ("mean", "sem")]
        + [
            "plsm_n",
            "baseline_n",
            "paper_plsm_hits_at_1_mean",
            "paper_plsm_hits_at_1_sem",
            "paper_baseline_hits_at_1_mean",
            "paper_baseline_hits_at_1_sem",
        ]
    )
    rows, csv_rows, curves = [], [], {}
    order = sorted(by, key=lambda k: (k[0], k[1], k[2] != "eval", k[2]))
    for label, family, name in order:
        sides = by[(label, family, name)]
        for h in sorted(set(sides[True]) | set(sides[False])):
            stat = {(v, m): mean_sem([r[m] for r in sides[v].get(h, [])]) for v in (True, False) for m in ("hits_at_1", "mrr")}
            n = [len(sides[v].get(h, [])) for v in (True, False)]
            ref = (
                slots
                if has_paper
                and family == "slots"
                and label == f"{slots['dataset']} {slots['num_objects']}"
                and name == "eval"
                and h == slots["horizon"]
                else None
            )
            row = (
                [label, CWM_LABEL.get(family, family), name, h]
                + [fmt(100 * stat[(v, m)][0], 100 * stat[(v, m)][1]) for m in ("hits_at_1", "mrr") for v in (True, False)]
                + [f"{n[0]} / {n[1]}"]
            )
            if has_paper:
                row += [fmt(100 * ref[v]["mean"], 100 * ref[v]["sem"]) if ref else "—" for v in ("plsm", "baseline")]
            rows.append(row)
            csv_rows.append(
                [label, family, name, h]
                + [x for v in (True, False) for m in ("hits_at_1", "mrr") for x in stat[(v, m)]]
                + n
                + (
                    [ref["plsm"]["mean"], ref["plsm"]["sem"], ref["baseline"]["mean"], ref["baseline"]["sem"]]
                    if ref
                    else [None] * 4
                )
            )
            if name == "eval":
                for v in (True, False):
                    if sides[v].get(h):
                        curves.setdefault((label, family), {}).setdefault(v, []).append((h, *stat[(v, "hits_at_1")]))
    write_csv(out / "cwm.csv", csv_header, csv_rows)
    text = (
        "## Contrastive world models (cwm_plsm.py)\n\nHits@1 and MRR on the eval set, in %, mean ± SEM over seeds "
        "(sample std / sqrt(n)); `eval` is the test set, `eval_objects_k` scenes with k objects, `eval_noise_s` "
        "images with pixel noise s.\n\n"
    ) + markdown(header, rows)
    if has_paper:
        text += f"\nPaper column: {slots['source']}.\n"
    plot_hits(out / "cwm_hits_vs_horizon.png", curves)
    return text


def plot_hits(path: Path, curves: dict) -> None:
    keys = sorted(curves)
    if not keys:
        return
    cols = min(3, len(keys))
    fig, axes = plt.subplots(
        math.ceil(len(keys) / cols), cols, figsize=(4 * cols, 3.2 * math.ceil(len(keys) / cols)), squeeze=False
    )
    for ax, key in zip(axes.flat, keys):
        for v, color in ((True, "tab:blue"), (False, "tab:orange")):
            pts = sorted(curves[key].get(v, []))
            if pts:
                h, m, sem = (np.array(x, dtype=float) for x in zip(*pts))
                ax.plot(h, 100 * m, "o-", color=color, label="PLSM" if v else "baseline")
                ax.fill_between(h, 100 * (m - np.nan_to_num(sem)), 100 * (m + np.nan_to_num(sem)), color=color, alpha=0.2)
        ax.set(title=f"{key[0]} ({CWM_LABEL.get(key[1], key[1])})", xlabel="prediction horizon", ylabel="Hits@1 (%)")
        ax.set_xticks(sorted({h for pts in curves[key].values() for h, _, _ in pts}))
        ax.legend()
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle("Hits@1 against horizon: mean ± SEM over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def with_eval(runs: list[dict]) -> list[dict]:
    """The RL runs that have a final evaluation; the others are named in a warning."""
    for s in runs:
        if not isinstance(s.get("eval_return_mean"), (int, float)):
            print(f"aggregate.py: warning: {s['_path']} has no eval_return_mean; left out", file=sys.stderr)
    return [s for s in runs if isinstance(s.get("eval_return_mean"), (int, float))]


def dmc_section(script, runs, paper, out: Path, curve_source: str) -> str:
    base_name, plsm_name = DMC_SCRIPTS[script]
    runs = with_eval(runs)
    by = defaultdict(lambda: defaultdict(list))
    for s in runs:
        by[group_key(s)[0]][bool(s["plsm"])].append(s)
    refs = paper.get("tdmpc_reference", {}) if paper and script == "tdmpc_plsm.py" else {}
    ref_cols = [
        ("tdmpc_1M", "TD-MPC @1M, tdmpc2 CSVs (± SEM)"),
        ("tdmpc_v1_500k", "TD-MPC v1 @500k (± SEM)"),
        ("tdmpc_v1_1M", "TD-MPC v1 @1M (± SEM)"),
    ]
    ref_cols = [(k, t) for k, t in ref_cols if any(k in refs.get("tasks", {}).get(env, {}) for env in by)]
    header = ["task", "env steps", f"{plsm_name} (ours)", f"{base_name} (ours)", "seeds PLSM / baseline"] + [
        t for _, t in ref_cols
    ]
    csv_header = ["task", "global_step", "plsm_mean", "plsm_ci95", "plsm_n", "baseline_mean", "baseline_ci95", "baseline_n"]
    csv_header += [f"paper_{k}_{x}" for k, _ in ref_cols for x in ("mean", "sem", "seeds")]
    rows, csv_rows, curves = [], [], {}
    for env in sorted(by):
        steps = sorted({s["global_step"] for v in by[env].values() for s in v})
        stat = {v: mean_ci([s["eval_return_mean"] for s in by[env][v]]) for v in (True, False)}
        n = [len(by[env][v]) for v in (True, False)]
        task_refs = refs.get("tasks", {}).get(env, {})
        step_text = f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}–{steps[-1]:,}"
        rows.append(
            [env, step_text, fmt(*stat[True], 1), fmt(*stat[False], 1), f"{n[0]} / {n[1]}"]
            + [
                fmt(task_refs[k]["mean"], task_refs[k]["sem"], 0) + f" (n={task_refs[k]['seeds']})" if k in task_refs else "—"
                for k, _ in ref_cols
            ]
        )
        csv_rows.append(
            [env, steps[-1], *stat[True], n[0], *stat[False], n[1]]
            + [
                x
                for k, _ in ref_cols
                for x in (
                    (task_refs[k]["mean"], task_refs[k]["sem"], task_refs[k]["seeds"])
                    if k in task_refs
                    else (None, None, None)
                )
            ]
        )
        curves[env] = {v: band([read_curve(s, curve_source) for s in by[env][v]]) for v in (True, False) if by[env][v]}
    stem = Path(script).stem
    write_csv(out / f"{stem}.csv", csv_header, csv_rows)
    plot_curves(out / f"{stem}_curves.png", curves, (plsm_name, base_name), "eval return")
    text = (
        f"## {plsm_name} vs {base_name} ({script})\n\nFinal evaluation return (the summary's eval_return_mean, the "
        "mean over its eval episodes), mean ± 95% CI over seeds (Student t, n - 1 degrees of freedom).\n\n"
    )
    text += markdown(header, rows)
    if ref_cols:
        text += f"\nReference columns: {refs['source']}\n"
    return text


def plot_curves(path: Path, curves: dict, names: tuple[str, str], ylabel: str, xlabel: str = "env steps") -> None:
    keys = [k for k in sorted(curves) if any(b is not None and len(b[0]) > 0 for b in curves[k].values())]
    if not keys:
        return
    cols = min(3, len(keys))
    rows_n = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.5 * cols, 3.3 * rows_n), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        for v, color, label in ((True, "tab:blue", names[0]), (False, "tab:orange", names[1])):
            b = curves[key].get(v)
            if b is not None and len(b[0]):
                x, m, half = b
                ax.plot(x, m, "o-" if len(x) < 3 else "-", color=color, label=label)
                ax.fill_between(x, m - half, m + half, color=color, alpha=0.2)
        ax.set(title=key, xlabel=xlabel, ylabel=ylabel)
        ax.legend()
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle("mean over seeds, shaded 95% CI (Student t)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def hns(score: float, random_score: float, human_score: float) -> float:
    return (score - random_score) / (human_score - random_score)


def atari_section(runs, paper_all, out: Path, args: Args, curve_source: str) -> str:
    table = json.loads(Path(args.paper_file).read_text())["atari100k"]["games"]  # random / human are always needed
    paper = paper_all.get("atari100k") if paper_all else None
    names = {g.lower(): g for g in table}
    by = defaultdict(lambda: defaultdict(list))
    for s in with_eval(runs):
        game = names.get(group_key(s)[0].lower())
        if game is None:
            print(f"aggregate.py: warning: {s['env']} is not an Atari 100k game; skipped", file=sys.stderr)
            continue
        if s.get("eval_truncated"):  # episodes cut below the protocol's 27k steps: no score of the protocol
            print(
                f"aggregate.py: warning: {s['_path']}: {s['eval_truncated']} evaluation episodes were cut short; skipped",
                file=sys.stderr,
            )
            continue
        by[game][bool(s["plsm"])].append(s)
    header = ["game", "random", "human", "SPR (ours)", "SPR+PLSM (ours)", "HNS SPR", "HNS SPR+PLSM", "seeds PLSM / SPR"]
    if paper:
        header += ["paper SPR", "paper SPR+PLSM", "paper HNS SPR", "paper HNS SPR+PLSM"]
    csv_header = [
        "game",
        "random",
        "human",
        "spr_mean",
        "spr_sem",
        "spr_plsm_mean",
        "spr_plsm_sem",
        "hns_spr_mean",
        "hns_spr_sem",
        "hns_spr_plsm_mean",
        "hns_spr_plsm_sem",
        "spr_n",
        "spr_plsm_n",
        "paper_spr",
        "paper_spr_plsm",
        "paper_hns_spr",
        "paper_hns_spr_plsm",
    ]
    rows, csv_rows, game_means, curves = [], [], {True: {}, False: {}}, {}
    for game in [g for g in table if g in by]:
        r, h = table[game]["random"], table[game]["human"]
        raw = {v: [s["eval_return_mean"] for s in by[game][v]] for v in (True, False)}
        for v in (True, False):
            for s in by[game][v]:
                if (
                    s.get("human_normalized_score") is not None
                    and abs(s["human_normalized_score"] - hns(s["eval_return_mean"], r, h)) > 1e-6
                ):
                    print(
                        f"aggregate.py: warning: {s['_path']}: human_normalized_score differs from the paper's "
                        "random/human scores",
                        file=sys.stderr,
                    )
        raw_stat = {v: mean_sem(raw[v]) for v in (True, False)}
        hns_stat = {v: mean_sem([hns(x, r, h) for x in raw[v]]) for v in (True, False)}
        for v in (True, False):
            if raw[v]:
                game_means[v][game] = hns_stat[v][0]
        p = table[game] if paper else None
        rows.append(
            [
                game,
                fmt(r, digits=1),
                fmt(h, digits=1),
                fmt(*raw_stat[False], 1),
                fmt(*raw_stat[True], 1),
                fmt(*hns_stat[False], 3),
                fmt(*hns_stat[True], 3),
                f"{len(raw[True])} / {len(raw[False])}",
            ]
            + (
                [
                    fmt(p["spr"], digits=1),
                    fmt(p["spr_plsm"], digits=1),
                    fmt(hns(p["spr"], r, h), digits=3),
                    fmt(hns(p["spr_plsm"], r, h), digits=3),
                ]
                if p
                else []
            )
        )
        csv_rows.append(
            [game, r, h, *raw_stat[False], *raw_stat[True], *hns_stat[False], *hns_stat[True], len(raw[False]), len(raw[True])]
            + ([p["spr"], p["spr_plsm"], hns(p["spr"], r, h), hns(p["spr_plsm"], r, h)] if p else [None] * 4)
        )
        curves[game] = {v: band([read_curve(s, curve_source) for s in by[game][v]]) for v in (True, False) if by[game][v]}
    # summary rows over the per-game means, as the paper's table
    paper_hns = {k: {g: hns(table[g][k], table[g]["random"], table[g]["human"]) for g in table} for k in ("spr", "spr_plsm")}
    for label, func in (
        ("mean HNS", statistics.fmean),
        ("median HNS", statistics.median),
        ("#superhuman", lambda xs: sum(x > 1 for x in xs)),
    ):
        ours = [func(list(game_means[v].values())) if game_means[v] else math.nan for v in (False, True)]
        cells = [f"**{label}**", "", "", "", "", *(fmt(x, digits=0 if label[0] == "#" else 3) for x in ours), ""]
        if paper:
            cells += [
                "",
                "",
                *(fmt(func(list(paper_hns[k].values())), digits=0 if label[0] == "#" else 3) for k in ("spr", "spr_plsm")),
            ]
        rows.append(cells)
    write_csv(out / "atari_per_game.csv", csv_header, csv_rows)
    text = (
        "## SPR+PLSM vs SPR on Atari 100k (spr_plsm.py)\n\nFinal evaluation score per game, mean ± SEM over seeds; "
        "HNS = (score - random) / (human - random) with the random and human scores of the paper's table. The "
        f"bottom rows are over the {len(game_means[True]) or len(game_means[False])} games' per-game means.\n\n"
    )
    text += markdown(header, rows)
    if paper:
        text += f"\nPaper columns: {paper['source']}; SPR: {paper['columns']['spr']}.\n"
    plot_hns_difference(out / "atari_hns_difference.png", game_means, paper_hns if paper else None)
    plot_curves(
        out / "atari_curves.png",
        {g: c for g, c in curves.items() if any(len(b[0]) > 1 for b in c.values() if b)},
        ("SPR+PLSM", "SPR"),
        "eval score",
        "agent steps",
    )
    if args.rliable:
        text += "\n" + rliable_section(by, table, paper, out, args)
    return text


def plot_hns_difference(path: Path, game_means: dict, paper_hns: dict | None) -> None:
    games = [g for g in game_means[True] if g in game_means[False]]
    if not games and not paper_hns:
        return
    if not games:  # only the paper's bars
        games = list(paper_hns["spr"])
    diff = {g: game_means[True][g] - game_means[False][g] for g in games if g in game_means[True] and g in game_means[False]}
    order = sorted(games, key=lambda g: diff.get(g, paper_hns["spr_plsm"][g] - paper_hns["spr"][g] if paper_hns else 0))
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(order)), 4))
    x = np.arange(len(order))
    if diff:
        vals = np.array([diff.get(g, np.nan) for g in order])
        ax.bar(
            x,
            vals,
            color=["tab:blue" if v >= 0 else "tab:red" for v in vals],
            label="ours: mean HNS(SPR+PLSM) - mean HNS(SPR)",
        )
    if paper_hns:
        ax.scatter(
            x,
            [paper_hns["spr_plsm"][g] - paper_hns["spr"][g] for g in order],
            marker="D",
            color="black",
            zorder=3,
            s=18,
            label="paper (App. I table)",
        )
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xticks(x, order, rotation=70, ha="right")
    ax.set(ylabel="HNS difference", title="SPR+PLSM minus SPR, human-normalized score per game")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def rliable_section(by, table, paper, out: Path, args: Args) -> str:
    try:
        from rliable import library as rly
        from rliable import metrics, plot_utils
    except ImportError as e:
        raise SystemExit(
            f"aggregate.py: error: the Atari aggregates need rliable ({e}); install it with pip install -e '.[sweep]', "
            "or pass --no-rliable"
        ) from None
    names = {True: "SPR+PLSM", False: "SPR"}
    present = [v for v in (False, True) if any(by[g][v] for g in by)]
    games = [g for g in table if g in by and all(by[g][v] for v in present)]
    if not games:
        return "### Aggregate human-normalized scores (rliable)\n\nNo game has runs of both variants: no aggregates.\n"
    n_runs = min(len(by[g][v]) for g in games for v in present)
    counts = {len(by[g][v]) for g in games for v in present}
    notes = []
    if len(games) < len(table):
        notes.append(f"{len(games)} of {len(table)} games have runs of every variant; the aggregates cover those only.")
    if len(counts) > 1:
        notes.append(f"seed counts differ across games; the first {n_runs} seeds (by seed) of each game are used.")
    scores = {}
    for v in present:
        cols = []
        for g in games:
            r, h = table[g]["random"], table[g]["human"]
            seeds = sorted(by[g][v], key=lambda s: s["seed"])[:n_runs]
            cols.append([hns(s["eval_return_mean"], r, h) for s in seeds])
        scores[names[v]] = np.array(cols, dtype=float).T  # (runs, games)
    metric_names = ["Median", "IQM", "Mean", "Optimality Gap"]

    def aggregate(x):
        return np.array(
            [
                metrics.aggregate_median(x),
                metrics.aggregate_iqm(x),
                metrics.aggregate_mean(x),
                metrics.aggregate_optimality_gap(x),
            ]
        )

    def estimates(*a, **kw):  # rliable 1.2 seeds arch's bootstrap with a RandomState, which arch 7 calls deprecated
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            return rly.get_interval_estimates(*a, **kw)

    point, ci = estimates(scores, aggregate, reps=args.reps, random_state=np.random.RandomState(args.seed))
    header = ["metric", *(f"{k} (ours)" for k in scores)]
    if paper:
        header += ["paper SPR", "paper SPR+PLSM"]
    paper_hns = {k: [hns(table[g][k], table[g]["random"], table[g]["human"]) for g in table] for k in ("spr", "spr_plsm")}
    paper_cells = {}
    if paper:
        paper_cells["Mean"] = [f"{paper['mean_hns'][k]:.3f}" for k in ("spr", "spr_plsm")]
        paper_cells["Median"] = [f"{statistics.median(paper_hns[k]):.3f}†" for k in ("spr", "spr_plsm")]
    rows, csv_rows = [], []
    for i, m in enumerate(metric_names):
        rows.append(
            [m, *(f"{point[k][i]:.3f} [{ci[k][0][i]:.3f}, {ci[k][1][i]:.3f}]" for k in scores)]
            + (paper_cells.get(m, ["—", "—"]) if paper else [])
        )
        csv_rows += [[m, k, point[k][i], ci[k][0][i], ci[k][1][i], n_runs, len(games)] for k in scores]
    if len(scores) == 2:
        poi_point, poi_ci = estimates(
            {"SPR+PLSM,SPR": (scores["SPR+PLSM"], scores["SPR"])},
            metrics.probability_of_improvement,
            reps=args.reps,
            random_state=np.random.RandomState(args.seed),
        )
        p, (lo, hi) = float(np.squeeze(poi_point["SPR+PLSM,SPR"])), np.squeeze(poi_ci["SPR+PLSM,SPR"])
        rows.append(["P(SPR+PLSM > SPR)", f"{p:.3f} [{lo:.3f}, {hi:.3f}]", ""] + (["—", "—"] if paper else []))
        csv_rows.append(["Probability of improvement", "SPR+PLSM,SPR", p, lo, hi, n_runs, len(games)])
    write_csv(out / "atari_aggregate.csv", ["metric", "algorithm", "point", "ci_low", "ci_high", "runs", "games"], csv_rows)
    fig, _ = plot_utils.plot_interval_estimates(
        point,
        ci,
        metric_names=metric_names,
        algorithms=list(scores),
        xlabel="Human Normalized Score",
        max_ticks=3,
        row_height=0.6,
        xlabel_y_coordinate=-0.4,
    )
    fig.savefig(out / "atari_rliable.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    text = (
        f"### Aggregate human-normalized scores (rliable)\n\n{n_runs} runs x {len(games)} games per algorithm; point "
        f"estimates with 95% stratified-bootstrap CIs ({args.reps} replications, percentile method); the probability "
        "of improvement is P(a random SPR+PLSM run beats a random SPR run on a random game).\n\n"
    )
    text += markdown(header, rows)
    if paper:
        text += (
            "\nPaper: the mean is the table's 'Mean' row; † the median is recomputed from the table's per-game means "
            "(the paper shows median, IQM and optimality gap only as a figure, App. E).\n"
        )
    return text + "".join(f"\nNote: {n}\n" for n in notes)


def main(args: Args) -> Path:
    runs = load_runs(args.runs_dir)
    if not runs:
        raise SystemExit(f"aggregate.py: error: no summary.json under {', '.join(args.runs_dir)}")
    out = Path(args.output_dir) if args.output_dir else Path(args.runs_dir[0]) / "aggregate"
    out.mkdir(parents=True, exist_ok=True)
    paper = json.loads(Path(args.paper_file).read_text()) if args.paper else None
    by_script = defaultdict(list)
    for s in runs:
        by_script[s["script"]].append(s)
    sections = []
    if "cwm_plsm.py" in by_script:
        sections.append(cwm_section(by_script["cwm_plsm.py"], paper, out))
    for script in DMC_SCRIPTS:
        if script in by_script:
            sections.append(dmc_section(script, by_script[script], paper, out, args.curves))
    if "spr_plsm.py" in by_script:
        sections.append(atari_section(by_script["spr_plsm.py"], paper, out, args, args.curves))
    for script in sorted(set(by_script) - {"cwm_plsm.py", "spr_plsm.py", *DMC_SCRIPTS}):
        print(f"aggregate.py: warning: no tables for {script}", file=sys.stderr)
    text = f"# Results\n\n{len(runs)} runs from {', '.join(args.runs_dir)}.\n\n" + "\n".join(sections)
    (out / "results.md").write_text(text)
    print(text)
    print(f"wrote {out}/: " + ", ".join(sorted(p.name for p in out.iterdir())))
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
