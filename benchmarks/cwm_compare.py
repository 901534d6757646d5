"""PLSM against its baseline over datasets and seeds, with a Markdown table of Hits@1 / MRR (mean +- SEM).

Runs cwm_plsm.py once with --plsm and once with --no-plsm per dataset and seed, one run after another (runs whose
summary.json exists are skipped, so a re-launch resumes), then prints Hits@1 at horizons 1, 5 and 10 and MRR at
10 as mean +- SEM over seeds.

    # the README's CPU-scale comparison: c-swm's small extractor, 15 epochs, shapes and cubes, 3 seeds
    python benchmarks/cwm_compare.py --epochs 15 --out runs/cpu_comparison
    # the paper's Table 1 (App. H), C-SWM with and without PLSM on cubes 9, 5 seeds, c-swm's settings (a GPU job)
    python benchmarks/cwm_compare.py --envs cubes --seeds 1 2 3 4 5 --epochs 100 --out runs/cswm_cubes9 \
        --flags "--arch slots --extractor large --learning-rate 5e-4 --batch-size 1024 --hinge state"
    # docs/img/cwm_frames.png: this repo's shapes and cubes frames beside c-swm's, for the states of c-swm's frames
    python benchmarks/cwm_compare.py --frames ../shared/reference/img/cswm_vs_project_frames.png
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# The reference picture: rows of states, columns c-swm shapes, project shapes, c-swm cubes, project cubes, each a
# 50 x 50 frame shown 4x (nearest), with these top-left corners.
PANEL_X, PANEL_Y, PANEL_SCALE = (60, 270, 480, 690), (25, 250, 475), 4


def frames_figure(reference: Path, out: Path) -> list[str]:
    """Draw this repo's shapes and cubes frames beside c-swm's frames of ``reference``, for the same states.

    The states are read off c-swm's shapes frames: object k is the cell holding most pixels of its Set1 colour.
    Returns one line per state with the pixels that differ.
    """
    sys.path.insert(0, str(ROOT))
    import matplotlib

    import datasets as D

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    img = np.asarray(Image.open(reference).convert("RGB"))
    s, size = PANEL_SCALE, 50 * PANEL_SCALE
    panels = [[img[y : y + size : s, x : x + size : s] for x in PANEL_X] for y in PANEL_Y]
    for row, y in zip(panels, PANEL_Y):
        for p, x in zip(row, PANEL_X):  # the picture must be the nearest-neighbour blow-up of 50 x 50 frames
            assert np.array_equal(p.repeat(s, 0).repeat(s, 1), img[y : y + size, x : x + size]), (x, y)
    set1 = np.round(D._hex_rgb(D.SET1) * 255).astype(int)
    fig, axes = plt.subplots(len(panels), 4, figsize=(10, 2.8 * len(panels)))
    lines = []
    for i, (shapes_ref, _, cubes_ref, _) in enumerate(panels):
        grid = np.full((1, 25), -1)
        for k, color in enumerate(set1):
            r, c = np.nonzero(np.all(np.abs(shapes_ref.astype(int) - color) <= 2, axis=-1))
            if len(r):
                grid[0, np.bincount(r // 10 * 5 + c // 10, minlength=25).argmax()] = k
        k = int(grid.max()) + 1
        shapes = D.render_shapes(grid, k)[0].transpose(1, 2, 0)
        cubes = D.render_cubes(grid)[0].transpose(1, 2, 0)
        n_shapes = int(np.any(shapes != shapes_ref, axis=-1).sum())
        diff = np.abs(cubes.astype(int) - cubes_ref)
        n_cubes = int((diff.max(axis=-1) > 20).sum())
        cells = [divmod(int(np.nonzero(grid[0] == j)[0][0]), 5) for j in range(k)]
        lines.append(
            f"state {i} (objects at {cells}): shapes {n_shapes} px differ; "
            f"cubes mean |diff| {diff.mean():.2f} / 255, {n_cubes} px by more than 20"
        )
        titles = ["c-swm shapes", f"this repo ({n_shapes} px differ)", "c-swm cubes", f"this repo ({n_cubes} px off > 20/255)"]
        for ax, frame, title in zip(axes[i], (shapes_ref, shapes, cubes_ref, cubes), titles):
            ax.imshow(frame, interpolation="nearest")
            ax.set_title(f"K={k}: {title}", fontsize=9)
            ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return lines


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
                if len(v) == 1:  # one seed: no spread to give
                    return f"{v[0]:.1f}"
                return f"{v.mean():.1f} ± {v.std(ddof=1) / np.sqrt(len(v)):.1f}"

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
    p.add_argument("--frames", type=Path, help="draw docs/img/cwm_frames.png against this c-swm reference picture")
    a = p.parse_args()
    if a.frames:
        print("\n".join(frames_figure(a.frames, ROOT / "docs" / "img" / "cwm_frames.png")))
        sys.exit()
    if not a.table_only:
        for env in a.envs:
            for seed in a.seeds:
                for model in ("plsm", "cwm"):
                    run_dir = a.out / f"{env}__{model}__{seed}"
                    if (run_dir / "summary.json").exists():
                        continue
                    flags = ["--env", env, *a.flags.split(), "--epochs", str(a.epochs), "--seed", str(seed)]
                    cmd = [
                        sys.executable,
                        str(ROOT / "cwm_plsm.py"),
                        *flags,
                        "--run-dir",
                        str(run_dir),
                        "--plsm" if model == "plsm" else "--no-plsm",
                    ]
                    print(" ".join(cmd[1:]), flush=True)
                    t = time.time()
                    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
                    print(f"  done in {time.time() - t:.0f} s", flush=True)
    print(table(a.out, a.envs, a.seeds))
