"""CPU-scale comparison of PLSM and CWM on shapes and cubes (README's results section).

Runs cwm_plsm.py with c-swm's small extractor and a reduced epoch budget, 3 seeds per model and dataset, one run
after another (runs whose summary.json exists are skipped, so a re-launch resumes), then prints Hits@1 and MRR at
horizons 1, 5 and 10 as mean +- SEM over seeds, as a Markdown table.

    python benchmarks/cwm_cpu_comparison.py --epochs 15 --out runs/cpu_comparison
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
                f"| {env} | {model} (n={len(runs)}) | "
                + " | ".join(cell(h) for h in (1, 5, 10))
                + f" | {cell(10, 'mrr')} | {minutes:.1f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["shapes", "cubes"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--epochs", type=int, default=15)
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
                    cmd = [
                        sys.executable,
                        str(ROOT / "cwm_plsm.py"),
                        "--env",
                        env,
                        "--encoder",
                        "small",
                        "--epochs",
                        str(a.epochs),
                        "--seed",
                        str(seed),
                        "--run-dir",
                        str(run_dir),
                        "--plsm" if model == "plsm" else "--no-plsm",
                    ]
                    print(" ".join(cmd[1:]), flush=True)
                    t = time.time()
                    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
                    print(f"  done in {time.time() - t:.0f} s", flush=True)
    print(table(a.out, a.envs, a.seeds))
