"""The CPU learning check of tdmpc_plsm.py: plot a run's eval curve against the reference's; prints the points.

    python tdmpc_plsm.py --env cartpole-swingup --total-timesteps 100000 --eval-freq 20000 --eval-episodes 5 \\
        --checkpoint-freq 20000 --run-dir runs/learn_cartpole_plsm        # about 2 h on 2 idle cores
    python benchmarks/tdmpc_learning_check.py runs/learn_cartpole_plsm --out docs/img/tdmpc_cartpole_check.png

It reads summary.json, or checkpoint.pt while the run is still going. The reference curve is nicklashansen/tdmpc's
v1 results CSV for cartpole-swingup (mean over 5 seeds, 10 eval episodes; fact sheet "Reference learning curves").
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

REFERENCE = {"cartpole-swingup": [(20_000, 98), (40_000, 574), (60_000, 825), (100_000, 859), (200_000, 873)]}

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="the PNG (default: {run_dir}/learning_check.png)")
    a = p.parse_args()
    if (a.run_dir / "summary.json").exists():
        s = json.loads((a.run_dir / "summary.json").read_text())
        curve, env, plsm = s["eval_curve"], s["env"], s["plsm"]
    else:
        ckpt = torch.load(a.run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
        curve, env, plsm = ckpt["eval_curve"], ckpt["args"]["env"], ckpt["args"]["plsm"]
    name = "TD-MPC + PLSM (ours)" if plsm else "TD-MPC (ours)"
    ref = REFERENCE.get(env, [])
    print("| env steps | " + name + " | reference TD-MPC (v1, 5 seeds) |\n|---|---|---|")
    for step, ret in curve:
        print(f"| {step} | {ret:.1f} | {dict(ref).get(step, '')} |")
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    ax.plot([s for s, _ in curve], [r for _, r in curve], marker="o", label=f"{name}, 1 seed")
    if ref:
        last = max(s for s, _ in curve)
        ax.plot(*zip(*[(s, r) for s, r in ref if s <= max(last, 100_000)]), marker="s", ls="--", label="TD-MPC v1 CSV")
    ax.set(xlabel="env steps", ylabel="eval return", title=env)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = a.out or a.run_dir / "learning_check.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
