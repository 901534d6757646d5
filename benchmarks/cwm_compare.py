"""PLSM against its baseline over datasets and seeds, with a Markdown table of Hits@1 / MRR (mean +- SEM).

Runs cwm_plsm.py once with --plsm and once with --no-plsm per dataset and seed, one run after another (runs whose
summary.json exists are skipped, so a re-launch resumes), then prints Hits@1 at horizons 1, 5 and 10 and MRR at
10 as mean +- SEM over seeds.

    # the README's CPU-scale comparison: c-swm's small extractor, 15 epochs, shapes and cubes, 3 seeds
    python benchmarks/cwm_compare.py --epochs 15 --out runs/cpu_comparison
    # the paper's Table 1 (App. H), C-SWM with and without PLSM on cubes 9, 5 seeds, c-swm's settings (a GPU job)
    python benchmarks/cwm_compare.py --envs cubes --seeds 1 2 3 4 5 --epochs 100 --out runs/cswm_cubes9 \
        --flags "--arch slots --extractor large --learning-rate 5e-4 --batch-size 1024 --hinge state"
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def table(out: Path, envs, seeds) -> str:
    lines = [
        "| dataset | model | " + " | ".join(f"Hits@1 h={h}" for h in (1, 5, 10)) + " | MRR h=10 | min/run |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in envs:
        for model in ("plsm", "cwm"):
            runs = [
                json.loads((out / f"{env}__{model}__{s}" / "summary.json").read_text())
                for s in seeds
                if (out / f"{env}__{model}__{s}" / "summary.json").exists()
            ]
            if not runs:
                continue

            def cell(h, key="hits_at_1", runs=runs):
                v = 100 * np.array([r["eval"][str(h)][key] for r in runs])
                sem = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
                return f"{v.mean():.1f} ± {sem:.1f}"

            minutes = np.mean([r["wall_time_s"] for r in runs]) / 60
            lines.append(
                f"| {env} | {runs[0]['model']} (n={len(runs)}) | "
                + " | ".join(cell(h) for h in (1, 5, 10))
                + f" | {cell(10, 'mrr')} | {minutes:.1f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["shapes", "cubes"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--epochs", type=int, default=15)
    p.add_argument("--flags", default="--encoder small", help="cwm_plsm.py flags for every run")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "cpu_comparison")
    p.add_argument("--table-only", action="store_true", help="only print the table of finished runs")
    a = p.parse_args()
    if not a.table_only:
        for env in a.envs:
            for seed in a.seeds:
                for model in ("plsm", "cwm"):
                    run_dir = a.out / f"{env}__{model}__{seed}"
                    if (run_dir / "summary.json").exists():
                        continue
                    flags = ["--env", env, *a.flags.split(), "--epochs", str(a.epochs), "--seed", str(seed)]
                    cmd = [sys.executable, str(ROOT / "cwm_plsm.py"), *flags, "--run-dir", str(run_dir),
                           "--plsm" if model == "plsm" else "--no-plsm"]  # fmt: skip
                    print(" ".join(cmd[1:]), flush=True)
                    t = time.time()
                    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
                    print(f"  done in {time.time() - t:.0f} s", flush=True)
    print(table(a.out, a.envs, a.seeds))
