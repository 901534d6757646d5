"""The CPU learning checks of tdmpc_plsm.py, tdmpc2_plsm.py and spr_plsm.py: plot runs' eval curves against the
reference's; prints the points.

    python tdmpc_plsm.py --env cartpole-swingup --total-timesteps 100000 --eval-freq 20000 --eval-episodes 5 \\
        --checkpoint-freq 20000 --run-dir runs/learn_cartpole_plsm        # about 1.5 h on 2 idle cores
    python tdmpc_plsm.py --env cartpole-swingup --total-timesteps 100000 --eval-freq 20000 --eval-episodes 5 \\
        --checkpoint-freq 20000 --run-dir runs/learn_cartpole_tdmpc --no-plsm
    python benchmarks/learning_check.py runs/learn_cartpole_plsm runs/learn_cartpole_tdmpc \\
        --out docs/img/tdmpc_cartpole_check.png

    python benchmarks/learning_check.py runs/walker_plsm runs/walker_tdmpc2 --out docs/img/tdmpc2_walker_check.png
    python benchmarks/learning_check.py runs/boxing_plsm runs/boxing_spr --out docs/img/spr_boxing_100k.png

It reads each run's summary.json, or its checkpoint.pt while the run is still going (memory-mapped: a checkpoint
with its replay buffer is not read whole). The references: for tdmpc_plsm.py nicklashansen/tdmpc's v1 results CSV
for cartpole-swingup (mean over 5 seeds, 10 eval episodes; fact sheet "Reference learning curves"); for
tdmpc2_plsm.py the 100k-step point of nicklashansen/tdmpc2's walker-walk CSV (mean of its 3 seeds, 947.7, 966.7 and
971.3, for the 5M model); for spr_plsm.py the paper's per-game means at 100k agent steps (benchmarks/
paper_results.json: SPR as rliable reports it, SPR + PLSM over 5 seeds), drawn as horizontal lines.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

REFERENCE = {  # (model, env): (label, points)
    ("TD-MPC", "cartpole-swingup"): (
        "TD-MPC v1 CSV, 5 seeds",
        [(20_000, 98), (40_000, 574), (60_000, 825), (100_000, 859), (200_000, 873)],
    ),
    ("TD-MPC2", "walker-walk"): ("TD-MPC2 CSV, 5M model, 3 seeds", [(100_000, 962)]),
}
ATARI = json.loads((Path(__file__).parent / "paper_results.json").read_text())["atari100k"]["games"]


def read_run(run_dir: Path) -> tuple[list, str, str, str]:
    """(eval curve, env, model, label) of a finished or running tdmpc_plsm.py, tdmpc2_plsm.py or spr_plsm.py run."""
    if (run_dir / "summary.json").exists():
        s = json.loads((run_dir / "summary.json").read_text())
    elif (run_dir / "checkpoint.pt").exists():
        s = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True, mmap=True)
    else:
        raise SystemExit(f"error: {run_dir} holds neither summary.json nor checkpoint.pt")
    models = {"tdmpc_plsm.py": "TD-MPC", "tdmpc2_plsm.py": "TD-MPC2", "spr_plsm.py": "SPR"}
    if s.get("script") is None:  # files from before the "script" key: only tdmpc2_plsm.py has --model-size
        s["script"] = "tdmpc2_plsm.py" if "model_size" in s["args"] else "tdmpc_plsm.py"
    if s["script"] not in models:
        raise SystemExit(f"error: {run_dir} is a {s['script']} run; this check plots {', '.join(models)} runs")
    curve, args, model = s["eval_curve"], s["args"], models[s["script"]]
    env = args["env"]
    if model == "SPR":  # the game's name as spr_plsm.py reads --env: Boxing, boxing, ALE/Boxing-v5
        key = env.removeprefix("ALE/").removesuffix("-v5").replace("_", "").lower()
        env = next((g for g in ATARI if g.lower() == key), env)
    label = f"{model} + PLSM (ours)" if args["plsm"] else f"{model} (ours)"
    if model == "TD-MPC2":  # the widths, not --model-size, which explicit --mlp-dim / --latent-dim override
        label += f", mlp {args['mlp_dim']}, latent {args['latent_dim']}"
    if args.get("bf16"):
        label += ", --bf16"
    return [(int(s), float(r)) for s, r in curve], env, model, label


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", type=Path, nargs="+", help="run directories of one script and one env")
    p.add_argument("--out", type=Path, default=None, help="the PNG (default: {first run_dir}/learning_check.png)")
    a = p.parse_args()
    runs = [read_run(d) for d in a.run_dirs]
    kinds = {(model, env) for _, env, model, _ in runs}
    if len(kinds) > 1:
        raise SystemExit(f"error: the runs are of different scripts or envs: {sorted(kinds)}")
    model, env = kinds.pop()
    ref_label, ref = REFERENCE.get((model, env), ("reference", []))
    ref, lines = dict(ref), []
    if model == "SPR" and env in ATARI:  # the paper's final scores, one line each
        ref_label, game = "paper at 100k: SPR / SPR + PLSM", ATARI[env]
        ref, lines = {100_000: f"{game['spr']} / {game['spr_plsm']}"}, [("SPR", game["spr"]), ("SPR + PLSM", game["spr_plsm"])]
    steps, x_label = sorted({s for curve, *_ in runs for s, _ in curve}), "agent steps" if model == "SPR" else "env steps"
    print(f"| {x_label} | " + " | ".join(label for *_, label in runs) + f" | {ref_label} |")
    print("|---" * (len(runs) + 2) + "|")
    for step in steps:
        cells = [f"{dict(curve)[step]:.1f}" if step in dict(curve) else "" for curve, *_ in runs]
        print(f"| {step} | " + " | ".join(cells) + f" | {ref.get(step, '')} |")
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for i, (curve, *_, label) in enumerate(runs):
        color = "tab:blue" if "PLSM" in label else "tab:orange"  # as benchmarks/aggregate.py colours the two variants
        if curve:
            ax.plot(*zip(*curve), marker="o", color=color if len(runs) <= 2 else f"C{i}", label=f"{label}, 1 seed")
    if lines:
        for (name, score), style in zip(lines, ("--", ":")):
            ax.axhline(score, ls=style, color="gray", label=f"paper, {name}: {score} (per-game mean at 100k)")
        ax.set_xlim(0, max(max(steps, default=0), 100_000) * 1.03)
    elif ref:
        last = max(max(steps, default=0), 100_000)
        ax.plot(*zip(*[(s, r) for s, r in ref.items() if s <= last]), marker="s", ls="--", color="gray", label=ref_label)
    ax.set(xlabel=x_label, ylabel="eval return", title=env)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), fontsize="small")  # below the axes: no curve hides
    fig.tight_layout()
    out = a.out or a.run_dirs[0] / "learning_check.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")
