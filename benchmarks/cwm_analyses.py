"""The paper's world-model analyses and figures, from cwm_plsm.py runs (docs/cwm_plsm.md#analyses).

    python benchmarks/cwm_analyses.py decode --checkpoint RUN/model.pt        # fig:decode, on a dsprites PLSM model
    python benchmarks/cwm_analyses.py norms --plsm RUN1/model.pt --cwm RUN2/model.pt   # fig:norms
    python benchmarks/cwm_analyses.py latent-pictures --out runs/pictures     # fig:demo (heart) and fig:regularization (wall)
    python benchmarks/cwm_analyses.py generalization --env shapes --out runs/gen   # fig:generalization, fewer objects
    python benchmarks/cwm_analyses.py generalization --env dsprites --out runs/gen # fig:generalization, pixel noise

The figure commands train their models with cwm_plsm.py (one subprocess per run; runs whose summary.json exists
are reused) and write PNGs and a JSON of their numbers into --out.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cwm_plsm as C  # noqa: E402
import datasets as D  # noqa: E402


def args_from_dict(saved: dict) -> C.Args:
    """The Args a model.pt or summary.json recorded (JSON turns tuples into lists)."""
    return C.Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in C.Args.__dataclass_fields__})


def load_model(path: str | Path, device: torch.device, flag: str = "--checkpoint"):
    """Rebuild the model a cwm_plsm.py --save-model wrote: (encoder, transition, checkpoint dict), or one error line."""
    ckpt = C.read_checkpoint(path, flag, C.MODEL_KEYS)
    encoder, transition = C.build_model(args_from_dict(ckpt["args"]), tuple(ckpt["obs_shape"]), ckpt["num_actions"], device)
    C.load_weights(f"{flag} {path}", {"encoder": encoder, "transition": transition}, ckpt)
    return encoder, transition, ckpt


@torch.no_grad()
def encode(encoder, obs: np.ndarray, device: torch.device, batch: int = 1000) -> torch.Tensor:
    return torch.cat([encoder(torch.from_numpy(obs[i : i + batch]).to(device)) for i in range(0, len(obs), batch)])


def ridge_r2(X: np.ndarray, Y: np.ndarray, alpha: float = 1.0, seed: int = 0) -> np.ndarray:
    """R^2 per column of Y of a ridge regression from X, fitted on 80% of the rows and scored on the other 20%."""
    idx = np.random.default_rng(seed).permutation(len(X))
    tr, te = idx[: int(0.8 * len(X))], idx[int(0.8 * len(X)) :]
    mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-8
    Xtr, Xte = (X[tr] - mu) / sd, (X[te] - mu) / sd
    ymu = Y[tr].mean(0)
    W = np.linalg.solve(Xtr.T @ Xtr + alpha * np.eye(X.shape[1]), Xtr.T @ (Y[tr] - ymu))
    resid = ((Y[te] - ymu - Xte @ W) ** 2).sum(0)
    return 1.0 - resid / np.maximum(((Y[te] - Y[te].mean(0)) ** 2).sum(0), 1e-12)


def action_variance_explained(delta: np.ndarray, actions: np.ndarray) -> float:
    """The fraction of the variance of the predicted changes explained by the action alone (eta^2).

    1 when every action has one effect whatever the state (PLSM's ideal), near 0 when the effect varies freely.
    """
    total = ((delta - delta.mean(0)) ** 2).sum()
    within = sum(((delta[actions == a] - delta[actions == a].mean(0)) ** 2).sum() for a in np.unique(actions))
    return float(1.0 - within / max(total, 1e-12))


def pca2(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(0)
    return x @ np.linalg.svd(x, full_matrices=False)[2][:2].T


@torch.no_grad()
def latents(encoder, transition, obs: np.ndarray, actions: np.ndarray):
    """z, h and the predicted change delta for a batch of observations and actions (cpu numpy)."""
    encoder.eval(), transition.eval()
    z = encode(encoder, obs, torch.device("cpu"))
    z_pred, h = transition(z, torch.from_numpy(actions))
    return z.numpy(), None if h is None else h.numpy(), (z_pred - z).numpy()


def eval_data(ckpt: dict, episodes: int) -> D.Episodes:
    args = args_from_dict(ckpt["args"])
    args.eval_episodes = episodes
    return C.load_split(args, "eval")


def decode(checkpoint: str, episodes: int) -> dict:
    """fig:decode: R^2 of linear (ridge) decoders of dsprites' factors from z and from h."""
    encoder, transition, ckpt = load_model(checkpoint, torch.device("cpu"))
    if ckpt["args"]["env"] != "dsprites" or ckpt["args"]["arch"] != "flat" or not ckpt["args"]["plsm"]:
        raise SystemExit("decode needs a flat PLSM model trained on dsprites (--env dsprites --plsm)")
    data = eval_data(ckpt, episodes)
    a0 = data.actions[:, 0]
    z, h, _ = latents(encoder, transition, data.observations(0), a0)
    factors = data.factors[:, 0]  # (N, sprites, 4): x, y, scale, rotation levels
    n, sprites, _ = factors.shape
    rows = {
        "z": ridge_r2(z, factors.reshape(n, -1)).reshape(sprites, 4).mean(0),
        "h": ridge_r2(h, factors.reshape(n, -1)).reshape(sprites, 4).mean(0),
    }
    acted, other = [], []
    for s in range(sprites):  # h computed for an action on sprite s, decoding sprite s vs the others
        m = a0 // 8 == s
        r2 = ridge_r2(h[m], factors[m].reshape(m.sum(), -1)).reshape(sprites, 4)
        acted.append(r2[s])
        other.append(np.delete(r2, s, axis=0).mean(0))
    rows["h | action on that sprite"] = np.mean(acted, 0)
    rows["h | action on another sprite"] = np.mean(other, 0)
    out = {k: dict(zip(D.DSPRITES_FACTORS, map(float, v)), mean=float(v.mean())) for k, v in rows.items()}
    print("| decoded from | " + " | ".join(D.DSPRITES_FACTORS) + " | mean |\n|---|---|---|---|---|---|")
    for k, v in out.items():
        print(f"| {k} | " + " | ".join(f"{v[f]:.3f}" for f in (*D.DSPRITES_FACTORS, "mean")) + " |")
    return out


def norms(plsm_ckpt: str, cwm_ckpt: str, episodes: int) -> dict:
    """fig:norms: mean ||h|| of PLSM relative to mean ||z|| of the baseline, and the dynamics weights' norms."""
    (pe, pt, pc), (ce, ct, _) = load_model(plsm_ckpt, torch.device("cpu")), load_model(cwm_ckpt, torch.device("cpu"))
    data = eval_data(pc, episodes)
    obs, a0 = data.observations(0), data.actions[:, 0]
    _, h, _ = latents(pe, pt, obs, a0)
    z_cwm, _, _ = latents(ce, ct, obs, a0)
    if h is None:
        raise SystemExit("norms needs a PLSM model (with a query network) for --plsm")

    def frobenius(transition):
        return [float(m.weight.norm()) for m in transition.dynamics if isinstance(m, torch.nn.Linear)]

    out = {
        "h_norm_plsm": float(np.linalg.norm(h.reshape(len(h), -1), axis=1).mean()),
        "z_norm_cwm": float(np.linalg.norm(z_cwm.reshape(len(z_cwm), -1), axis=1).mean()),
        "dynamics_frobenius_plsm": frobenius(pt),
        "dynamics_frobenius_cwm": frobenius(ct),
    }
    out["h_over_z"] = out["h_norm_plsm"] / out["z_norm_cwm"]
    print(f"mean ||h|| (PLSM) / mean ||z|| (CWM) = {out['h_norm_plsm']:.4g} / {out['z_norm_cwm']:.4g} = {out['h_over_z']:.3g}")
    print("| dynamics layer | Frobenius norm, PLSM | Frobenius norm, CWM |\n|---|---|---|")
    for i, (p, c) in enumerate(zip(out["dynamics_frobenius_plsm"], out["dynamics_frobenius_cwm"])):
        print(f"| Linear {i} | {p:.2f} | {c:.2f} |")
    return out


def train(out: Path, name: str, flags: list[str]) -> Path:
    """Run cwm_plsm.py with --save-model into out/name unless it already finished; return the run dir.

    Its output passes through: its progress lines (with the run's training ETA) are the figure's progress, since each
    run takes minutes to hours."""
    run = out / name
    if not (run / "summary.json").exists():
        cmd = [sys.executable, str(ROOT / "cwm_plsm.py"), *flags, "--save-model", "--run-dir", str(run)]
        print(" ".join(cmd[1:]), flush=True)
        if subprocess.run(cmd, cwd=ROOT).returncode:
            raise SystemExit(f"cwm_analyses.py: error: the run in {run} failed (its last line above says why)")
    return run


def latent_pictures(out: Path, flags: list[str], l1: float, l2: float) -> dict:
    """fig:demo (heart: the predicted changes, PCA) and fig:regularization (wall: the latent layout, PCA)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = {}
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    for ax, (name, model_flags) in zip(axes, [("CWM", ["--no-plsm"]), ("PLSM", ["--plsm"])]):
        run = train(out, f"heart_{name.lower()}", ["--env", "heart", *model_flags, *flags])
        encoder, transition, ckpt = load_model(run / "model.pt", torch.device("cpu"))
        data = eval_data(ckpt, ckpt["args"]["eval_episodes"] or 1000)
        obs = np.concatenate([data.observations(t) for t in range(data.episode_length)])
        actions = data.actions.T.reshape(-1)
        _, _, delta = latents(encoder, transition, obs, actions)
        score = action_variance_explained(delta, actions)
        result[f"heart_{name.lower()}_action_variance_explained"] = score
        p = pca2(delta)
        ax.scatter(p[:, 0], p[:, 1], c=actions, cmap="tab10", s=3, alpha=0.5)
        ax.set(title=f"{name}: predicted changes (PCA)\nvariance explained by the action: {score:.3f}", xticks=[], yticks=[])
    fig.tight_layout()
    fig.savefig(out / "heart_deltas.png", dpi=120)
    plt.close(fig)

    models = [("no regularisation", ["--no-plsm"]), ("L1 on z", ["--no-plsm", "--z-l1", str(l1)]),
              ("L2 on z", ["--no-plsm", "--z-l2", str(l2)]), ("PLSM", ["--plsm"])]  # fmt: skip
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    for ax, (name, model_flags) in zip(axes, models):
        run = train(out, "wall_" + name.split()[0].lower(), ["--env", "wall", *model_flags, *flags])
        encoder, transition, ckpt = load_model(run / "model.pt", torch.device("cpu"))
        data = eval_data(ckpt, ckpt["args"]["eval_episodes"] or 1000)
        pos = data.factors[:, :, 0].reshape(-1, 2).astype(int)  # the dot's cell in every eval frame
        z, _, _ = latents(encoder, transition, data.frames.reshape(-1, *data.frames.shape[2:]), np.zeros(len(pos), int))
        cells = {tuple(c): z[(pos == c).all(1)].mean(0) for c in np.unique(pos, axis=0)}
        keys = list(cells)
        p = dict(zip(keys, pca2(np.stack([cells[k] for k in keys]))))
        for (r, c), xy in p.items():
            for nb in ((r + 1, c), (r, c + 1)):
                if nb in p:
                    ax.plot([xy[0], p[nb][0]], [xy[1], p[nb][1]], color="0.6", lw=0.8)
        ax.scatter(*np.array(list(p.values())).T, c=[c for _, c in keys], cmap="coolwarm", s=12, zorder=3)
        spread = float(
            np.linalg.norm(np.stack([cells[k] for k in keys]) - np.mean([cells[k] for k in keys], 0), axis=1).mean()
        )
        result[f"wall_{name.split()[0].lower()}_latent_spread"] = spread
        ax.set(title=f"{name}\nmean distance from centre {spread:.2f}", xticks=[], yticks=[])
    fig.suptitle("wall world: latent position of every cell (PCA), neighbours joined, colour = column")
    fig.tight_layout()
    fig.savefig(out / "wall_latents.png", dpi=120)
    plt.close(fig)
    return result


def generalization(out: Path, env: str, seeds: list[int], flags: list[str]) -> dict:
    """fig:generalization: Hits@1 against horizon per condition, PLSM and CWM (mean +- SEM over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extra = ["--eval-noise", "0.1", "0.2"] if env == "dsprites" else ["--eval-objects", *map(str, range(1, 8))]
    summaries = {"plsm": [], "cwm": []}
    for m in summaries:
        for seed in seeds:
            run = train(
                out,
                f"{env}_{m}_{seed}",
                ["--env", env, "--plsm" if m == "plsm" else "--no-plsm", "--seed", str(seed), *extra, *flags],
            )
            summaries[m].append(json.loads((run / "summary.json").read_text()))
    conditions = [k for k in summaries["plsm"][0] if k.startswith("eval")]
    fig, axes = plt.subplots(1, len(conditions), figsize=(2.6 * len(conditions), 2.8), sharey=True, squeeze=False)
    result = {}
    for ax, cond in zip(axes[0], conditions):
        for m, color in (("plsm", "C3"), ("cwm", "C0")):
            hs = sorted(summaries[m][0][cond], key=int)
            v = 100 * np.array([[s[cond][h]["hits_at_1"] for h in hs] for s in summaries[m]])
            mean, sem = v.mean(0), (v.std(0, ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.zeros(len(hs)))
            x = [int(h) for h in hs]
            ax.plot(x, mean, color=color, marker="o", label=m.upper())
            ax.fill_between(x, mean - sem, mean + sem, color=color, alpha=0.2)
            result[f"{cond}_{m}"] = dict(zip(hs, map(float, mean / 100)))  # fractions, as in summary.json
        ax.set(title=cond.replace("eval_", "").replace("_", " ") if cond != "eval" else "in distribution", xlabel="horizon")
    axes[0, 0].set_ylabel("Hits@1 (%)")
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(out / f"generalization_{env}.png", dpi=120)
    plt.close(fig)
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("decode", help="fig:decode on a dsprites PLSM model.pt")
    d.add_argument("--checkpoint", required=True)
    d.add_argument("--eval-episodes", type=int, default=10000)
    n = sub.add_parser("norms", help="fig:norms from a PLSM and a CWM model.pt")
    n.add_argument("--plsm", required=True)
    n.add_argument("--cwm", required=True)
    n.add_argument("--eval-episodes", type=int, default=10000)
    for name in ("latent-pictures", "generalization"):
        s = sub.add_parser(name)
        s.add_argument("--out", type=Path, required=True)
        s.add_argument("--flags", default="--encoder small --epochs 20", help="cwm_plsm.py flags for every run")
        if name == "latent-pictures":
            s.add_argument("--l1", type=float, default=0.01, help="weight of the L1 baseline's penalty on z")
            s.add_argument("--l2", type=float, default=0.01, help="weight of the L2 baseline's penalty on z")
        else:
            s.add_argument("--env", choices=["shapes", "cubes", "dsprites"], required=True)
            s.add_argument("--seeds", type=int, nargs="+", default=[1])
    a = p.parse_args()
    if a.what == "decode":
        res, path = decode(a.checkpoint, a.eval_episodes), Path(a.checkpoint).with_name("decode.json")
    elif a.what == "norms":
        res, path = norms(a.plsm, a.cwm, a.eval_episodes), Path(a.plsm).with_name("norms.json")
    else:
        a.out.mkdir(parents=True, exist_ok=True)
        if a.what == "latent-pictures":
            res, path = latent_pictures(a.out, a.flags.split(), a.l1, a.l2), a.out / "latent_pictures.json"
        else:
            res, path = generalization(a.out, a.env, a.seeds, a.flags.split()), a.out / f"generalization_{a.env}.json"
        print(json.dumps(res, indent=1))
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path}")
