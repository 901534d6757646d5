"""A short CPU training check of repo_plsm.py: cartpole-swingup with procedural backgrounds, PLSM then RePo, at a
CPU-scale config, plus a uniform-random policy on the same eval env; prints loss and return tables and writes a
figure. Asserts nothing.

    OMP_NUM_THREADS=1 python benchmarks/repo_check.py --out runs/repo_check            # train both (about 15 min each)
    OMP_NUM_THREADS=1 python benchmarks/repo_check.py --out runs/repo_check_bf16 --bf16   # the same with --bf16
    python benchmarks/repo_check.py --out runs/repo_check --skip-train                   # only summarise existing runs
    python benchmarks/repo_check.py --out runs/repo_check --figure docs/img/repo_cpu_check.png
    python benchmarks/repo_check.py --backgrounds-figure docs/img/repo_backgrounds.png   # only the compositing figure
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ["--env", "cartpole-swingup", "--total-timesteps", "10000", "--learning-starts", "2000", "--batch-size", "16",
          "--chunk-length", "32", "--train-steps", "20", "--eval-freq", "5000", "--eval-episodes", "3"]  # fmt: skip
KEYS = ("losses/reward_loss", "losses/kl_div", "losses/lagrange_multiplier", "losses/plsm_reg", "stats/h_norm",
        "stats/z_norm", "losses/actor_loss", "losses/value_loss")  # fmt: skip


TASKS = ("walker-run", "hopper-stand", "cheetah-run", "cartpole-swingup", "reacher-easy")


def random_policy_returns(episodes: int, eval_backgrounds: str) -> list[float]:
    """A uniform-random policy on the training runs' eval env (seed 1 + 10000, procedural videos)."""
    sys.path.insert(0, str(ROOT))
    import repo_plsm as R

    _, eval_videos = R.background_sets(R.Args(eval_backgrounds=eval_backgrounds))
    env = R.DistractingDMC("cartpole-swingup", 1 + 10_000, eval_videos, 2, 1000)
    rng, returns = np.random.default_rng(0), []
    for _ in range(episodes):
        env.reset()
        done, total = False, 0.0
        while not done:
            _, reward, done, _ = env.step(rng.uniform(-1, 1, env.action_dim))
            total += reward
        returns.append(total)
    return returns


def backgrounds_figure(path: str, key: str, steps: int = 20) -> None:
    """Plain frame, composite and mask (white: the video's pixels) of TASKS after ``steps`` random agent steps, with
    the first procedural training video; prints the share of each frame replaced and of the floor kept."""
    sys.path.insert(0, str(ROOT))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import repo_plsm as R

    train, _ = R.background_sets(R.Args())
    fig, axes = plt.subplots(3, len(TASKS), figsize=(2.2 * len(TASKS), 7))
    for col, task in enumerate(TASKS):
        env = R.DistractingDMC(task, 1, train[:1], 2, 1000, key=key)
        env.reset()
        rng = np.random.default_rng(0)
        for _ in range(steps):
            obs, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
        plain, mask = env.render(plain=True), env.mask()
        model, physics = env.env.physics.model, env.env.physics
        seg = physics.render(64, 64, camera_id=env.camera, segmentation=True)
        floor = [
            i
            for i in range(model.ngeom)
            if model.geom_matid[i] >= 0 and model.id2name(model.geom_matid[i], "material") == "grid"
        ]
        floor_px = np.isin(seg[..., 0], floor) & (seg[..., 1] == 5)
        print(
            f"{task}: {mask.mean():.1%} of the frame replaced; the floor covers {floor_px.mean():.1%}, "
            f"{1 - mask[floor_px].mean():.1%} of it kept"
        )
        for row, (img, title) in enumerate(((plain, "plain"), (obs.transpose(1, 2, 0), "composite"), (mask, "mask"))):
            axes[row, col].imshow(
                img, cmap="gray" if img.ndim == 2 else None, vmin=0, vmax=1 if img.ndim == 2 else None, interpolation="nearest"
            )
            axes[row, col].set(xticks=[], yticks=[], title=f"{task}\n{title}" if row == 0 else title)
    fig.suptitle(f"repo_plsm.py backgrounds (--background-key {key}); mask: white = video", fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def scalars(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {k: [(e.step, e.value) for e in acc.Scalars(k)] for k in acc.Tags()["scalars"]}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="runs/repo_check")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--random-episodes", type=int, default=3)
    p.add_argument("--figure", default=None)
    p.add_argument("--eval-backgrounds", default="train", help="repo_plsm.py's --eval-backgrounds for the runs")
    p.add_argument("--bf16", action="store_true", help="train with repo_plsm.py's --bf16 (give it its own --out)")
    p.add_argument("--backgrounds-figure", default=None, help="only draw the compositing figure to this path")
    p.add_argument("--background-key", default="reference", help="repo_plsm.py's --background-key for that figure")
    cli = p.parse_args()
    if cli.backgrounds_figure:
        backgrounds_figure(cli.backgrounds_figure, cli.background_key)
        raise SystemExit(0)
    out = Path(cli.out)
    runs = {"PLSM": out / "plsm", "RePo": out / "repo"}
    if not cli.skip_train:
        for name, flag in (("PLSM", "--plsm"), ("RePo", "--no-plsm")):
            if not (runs[name] / "summary.json").exists():
                cmd = [
                    sys.executable,
                    str(ROOT / "repo_plsm.py"),
                    *CONFIG,
                    flag,
                    "--eval-backgrounds",
                    cli.eval_backgrounds,
                    *(["--bf16"] if cli.bf16 else []),
                    "--run-dir",
                    str(runs[name]),
                ]
                subprocess.run(cmd, check=True, env={**os.environ})
    random_returns = random_policy_returns(cli.random_episodes, cli.eval_backgrounds) if cli.random_episodes else []
    if random_returns:
        print(f"random policy: eval returns {[round(r, 1) for r in random_returns]}, mean {np.mean(random_returns):.1f}")
    curves = {}
    for name, run_dir in runs.items():
        s = json.loads((run_dir / "summary.json").read_text())
        tb = curves[name] = scalars(run_dir)
        print(
            f"\n{name}: eval curve {[(st, round(r, 1)) for st, r in s['eval_curve']]}, final "
            f"{s['eval_return_mean']:.1f} +- {s['eval_return_std']:.1f}, wall {s['wall_time_s'] / 60:.1f} min"
        )
        print(f"{'key':<28} " + " ".join(f"{st:>9}" for st, _ in tb["losses/reward_loss"]))
        for k in KEYS:
            if k in tb:
                print(f"{k:<28} " + " ".join(f"{v:>9.3g}" for _, v in tb[k]))
    if cli.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 4, figsize=(14, 3))
        for name, tb in curves.items():
            for ax, k in zip(axes, ("losses/reward_loss", "losses/kl_div", "losses/lagrange_multiplier")):
                ax.plot(*zip(*tb[k]), marker="o", ms=3, label=name)
                ax.set(title=k, xlabel="env steps")
            axes[3].plot(*zip(*tb["eval/episodic_return"]), marker="o", label=name)
        axes[1].axhline(3.0, color="k", ls=":", lw=1, label="target KL")
        axes[2].set_yscale("log")
        if random_returns:
            axes[3].axhline(np.mean(random_returns), color="gray", ls="--", label="random policy")
        axes[3].set(title="eval/episodic_return", xlabel="env steps")
        for ax in axes:
            ax.legend(fontsize=7)
        fig.tight_layout()
        Path(cli.figure).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(cli.figure, dpi=110)
        print(f"wrote {cli.figure}")
