# docs and experiment results can be found at docs/cwm_plsm.md
"""Contrastive world model (CWM) with Parsimonious Latent Space Model dynamics: Saanum, Dayan & Schulz (2024), Sec. 4.

PLSM:  z = e(s),  h = f(z, a),  z' = z + d(h, a),  loss = contrastive (Eq. 9) + beta * ||h||^2.
CWM:   z = e(s),  z' = z + d(z, a),  loss = contrastive (Eq. 9)         (--no-plsm, the paper's baseline)
Trained on offline transitions from ``datasets.py`` and scored, as c-swm, by Hits@1 and MRR of multi-step
latent predictions ranked against every other eval sample's prediction.
"""

import json
import os
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import datasets


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch); the datasets have their own --data-seed"""
    torch_deterministic: bool = True
    """if toggled, sets `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "plsm"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    run_dir: str | None = None
    """where outputs go; default runs/{env}__{exp_name}__{seed}__{unix_time}"""
    save_model: bool = False
    """whether to save the model to {run_dir}/model.pt at the end"""
    eval_only: bool = False
    """only evaluate the model in --checkpoint (no training)"""
    checkpoint: str | None = None
    """a model.pt to evaluate with --eval-only"""

    # Data arguments
    env: Literal["shapes", "cubes", "pong", "spaceinvaders", "dsprites", "bouncing", "movi"] = "shapes"
    """the dataset; bouncing is an action-free stand-in for MOVi-E, movi reads exported MOVi-E frames"""
    data_dir: str | None = None
    """dataset cache folder; default $PLSM_DATA_DIR, else ~/.cache/plsm"""
    data_seed: int = 1
    """seed of the training set; the eval set uses data_seed + 1"""
    num_objects: int = 9
    """objects in the shapes / cubes grid worlds (the paper: 9; c-swm: 5)"""
    train_episodes: int | None = None
    """training episodes; default per dataset (1000 for all but movi, which uses every video)"""
    eval_episodes: int | None = None
    """eval episodes, one sample each; default 10,000 for grid worlds and dsprites, 100 for Atari, 1000 bouncing"""
    dsprites_path: str | None = None
    """optional path to the real dsprites_ndarray_*.npz; without it sprites are rendered procedurally"""
    movi_dir: str | None = None
    """folder with exported MOVi-E frames: {movi_dir}/{train,validation}/<video>/<frame>.png (for --env movi)"""

    # Algorithm specific arguments
    epochs: int | None = None
    """training epochs; default 100, and 200 for Atari (c-swm)"""
    batch_size: int = 512
    """the batch size (the paper's Table 2)"""
    learning_rate: float = 1e-3
    """Adam's learning rate (the paper's Table 2)"""
    encoder: Literal["cnn", "small"] = "cnn"
    """cnn: the paper's App. J.2 CNN + MLP; small: c-swm's 10x10 stride-10 object extractor + MLP (CPU scale)"""
    small_maps: int = 9
    """feature maps of the small extractor"""
    hidden_dim: int = 512
    """hidden units of every MLP"""
    latent_dim: int = 50
    """|z|"""
    margin: float = 1.0
    """hinge margin lambda"""
    hinge: Literal["prediction", "state", "next"] = "prediction"
    """what the negative is compared with: prediction (Eq. 9), state z_t (c-swm's code), next z_{t+1} (c-swm's paper)"""

    # PLSM specific arguments
    plsm: bool = True
    """PLSM dynamics z' = z + d(f(z, a), a) with beta * ||h||^2; --no-plsm is the CWM baseline z' = z + d(z, a)"""
    beta: float = 0.1
    """weight of the PLSM regulariser beta * ||h||^2"""
    query_dim: int = 50
    """|h|, the query network's output size"""

    # Evaluation arguments
    horizons: tuple[int, ...] = (1, 5, 10)
    """prediction horizons to score"""
    eval_objects: tuple[int, ...] = ()
    """also score scenes with only k objects present (shapes / cubes; the paper: 1 to 7)"""
    eval_noise: tuple[float, ...] = ()
    """also score eval images with Gaussian pixel noise of these sigmas (the paper: 0.1 0.2 on dsprites)"""
    eval_chunk: int = 512
    """rows of the eval distance matrix computed at once (memory: rows x eval episodes floats)"""
    log_freq: int = 20
    """training steps between logged losses"""


# (train episodes, train transitions per episode, eval episodes, default epochs); eval episodes have 10 transitions
DATA_DEFAULTS = {
    "shapes": (1000, 100, 10000, 100),
    "cubes": (1000, 100, 10000, 100),
    "pong": (1000, 10, 100, 200),
    "spaceinvaders": (1000, 10, 100, 200),
    "dsprites": (1000, 100, 10000, 100),
    "bouncing": (1000, 20, 1000, 100),
    "movi": (None, 20, None, 100),
}
EVAL_LENGTH = 10
SHAPING_ARGS = ("env", "num_objects", "encoder", "small_maps", "hidden_dim", "latent_dim", "plsm", "query_dim")


def check_args(args: Args) -> None:
    """Stop with one clear line on bad input, before any work is done."""
    problems = []
    if args.beta < 0:
        problems.append(f"--beta must be >= 0, got {args.beta}")
    for name in ("batch_size", "learning_rate", "hidden_dim", "latent_dim", "query_dim", "eval_chunk", "log_freq"):
        if getattr(args, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("epochs", "train_episodes", "eval_episodes"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if not args.horizons or any(not 1 <= h <= EVAL_LENGTH for h in args.horizons):
        problems.append(f"--horizons must be in [1, {EVAL_LENGTH}] (eval episodes have 10 steps), got {args.horizons}")
    if args.env in ("shapes", "cubes") and not 1 <= args.num_objects <= 24:
        problems.append(f"--num-objects must be in [1, 24] on a 5x5 grid, got {args.num_objects}")
    if args.eval_objects and args.env not in ("shapes", "cubes"):
        problems.append(f"--eval-objects needs --env shapes or cubes, got {args.env}")
    if any(not 1 <= k <= args.num_objects for k in args.eval_objects):
        problems.append(f"--eval-objects must be in [1, --num-objects={args.num_objects}], got {args.eval_objects}")
    if any(s < 0 for s in args.eval_noise):
        problems.append(f"--eval-noise sigmas must be >= 0, got {args.eval_noise}")
    if args.dsprites_path is not None and not Path(args.dsprites_path).is_file():
        problems.append(f"--dsprites-path {args.dsprites_path} does not exist; give dsprites_ndarray_*.npz or omit it")
    if args.env == "movi" and (args.movi_dir is None or not Path(args.movi_dir, "train").is_dir()):
        problems.append(
            f"--env movi needs --movi-dir with train/ and validation/ folders of exported MOVi-E frames "
            f"(got {args.movi_dir}); without MOVi-E, use --env bouncing, its action-free stand-in"
        )
    if args.eval_only and (args.checkpoint is None or not Path(args.checkpoint).is_file()):
        problems.append(f"--eval-only needs --checkpoint pointing to a model.pt, got {args.checkpoint}")
    if problems:
        raise SystemExit("cwm_plsm.py: error: " + "; ".join(problems))


def load_split(args: Args, split: str, present_objects: int | None = None) -> datasets.Episodes:
    """The training or eval set of ``args.env``, from the cache or freshly generated."""
    train_n, train_len, eval_n, _ = DATA_DEFAULTS[args.env]
    if split == "train":
        kw = dict(num_episodes=args.train_episodes or train_n, episode_length=train_len, seed=args.data_seed)
    else:
        kw = dict(num_episodes=args.eval_episodes or eval_n, episode_length=EVAL_LENGTH, seed=args.data_seed + 1)
    kw["data_dir"] = args.data_dir
    if args.env in ("shapes", "cubes"):
        return getattr(datasets, args.env)(num_objects=args.num_objects, present_objects=present_objects, **kw)
    if args.env in ("pong", "spaceinvaders"):
        return datasets.atari(args.env, **kw)
    if args.env == "dsprites":
        return datasets.dsprites(dsprites_path=args.dsprites_path, **kw)
    if args.env == "bouncing":
        return datasets.bouncing(**kw)
    data = datasets.movi(args.movi_dir, "train" if split == "train" else "validation", kw["episode_length"],
                         data_dir=args.data_dir)  # fmt: skip
    n = args.train_episodes if split == "train" else args.eval_episodes
    return datasets.Episodes(data.frames[:n], data.actions[:n], 0, data.stack) if n else data


def stack_obs(frames: torch.Tensor, e: torch.Tensor, t: torch.Tensor, stack: int) -> torch.Tensor:
    """uint8 observations at steps ``t`` of episodes ``e``: ``stack`` frames, newest first, along channels."""
    return torch.cat([frames[e, t + stack - 1 - k] for k in range(stack)], dim=1)


# ALGO LOGIC: initialize agent here:
def mlp(inp: int, out: int, hidden: int) -> nn.Sequential:
    """c-swm's MLP with 2 hidden layers: Linear-ReLU-Linear-LayerNorm-ReLU-Linear."""
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, out)
    )


class Encoder(nn.Module):
    """z = e(s): a CNN over the (stacked) frames, then an MLP to |z|."""

    def __init__(self, obs_shape: tuple, kind: str, small_maps: int, hidden: int, latent_dim: int):
        super().__init__()
        c = obs_shape[0]
        if kind == "cnn":  # the paper's App. J.2 CNN
            self.cnn = nn.Sequential(
                nn.Conv2d(c, 32, 3, stride=2), nn.ReLU(),
                nn.Conv2d(32, 32, 3), nn.ReLU(),
                nn.Conv2d(32, 32, 3), nn.ReLU(),
                nn.Conv2d(32, 32, 3), nn.ReLU(),
            )  # fmt: skip
        else:  # c-swm's small object extractor: one 10x10 patch per grid cell
            self.cnn = nn.Sequential(
                nn.Conv2d(c, 32, 10, stride=10), nn.BatchNorm2d(32), nn.ReLU(), nn.Conv2d(32, small_maps, 1), nn.Sigmoid()
            )
        with torch.no_grad():
            n = self.cnn(torch.zeros(1, *obs_shape)).numel()
        self.mlp = mlp(n, latent_dim, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.cnn(obs.float() / 255.0).flatten(1))


class Transition(nn.Module):
    """Residual latent dynamics. Returns the predicted next latent and the query h (None for the baseline)."""

    def __init__(self, latent_dim: int, num_actions: int, hidden: int, plsm: bool, query_dim: int):
        super().__init__()
        self.num_actions = num_actions  # 0 for action-free data: h = f(z), delta = d(h)
        if plsm:
            self.query = mlp(latent_dim + num_actions, query_dim, hidden)  # PLSM: query network h = f(z, a)
            self.dynamics = mlp(query_dim + num_actions, latent_dim, hidden)  # PLSM: delta = d(h, a)
        else:
            self.query = None
            self.dynamics = mlp(latent_dim + num_actions, latent_dim, hidden)  # delta = d(z, a)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        a = F.one_hot(a, self.num_actions).to(z.dtype) if self.num_actions else z.new_zeros(len(z), 0)
        if self.query is None:
            return z + self.dynamics(torch.cat([z, a], dim=-1)), None
        h = self.query(torch.cat([z, a], dim=-1))  # PLSM: h = f(z, a)
        return z + self.dynamics(torch.cat([h, a], dim=-1)), h  # PLSM: z' = z + d(h, a)


def contrastive_loss(z, z_next, z_pred, h, neg_idx, margin: float, beta: float, hinge: str):
    """Eq. 9 plus the PLSM term: ||z' - z_pred||^2 + max(0, margin - ||z_neg - anchor||^2) + beta ||h||^2.

    The negatives are the batch's z_t under one random permutation ``neg_idx`` (as c-swm draws them). ``hinge``
    picks the anchor: ``prediction`` (Eq. 9), ``state`` z_t (c-swm's code), ``next`` z_{t+1} (c-swm's paper).
    Squared norms are summed over latent dimensions and averaged over the batch.
    """
    positive = (z_pred - z_next).pow(2).sum(-1).mean()
    anchor = {"prediction": z_pred, "state": z, "next": z_next}[hinge]
    negative = F.relu(margin - (z[neg_idx] - anchor).pow(2).sum(-1)).mean()
    terms = {"contrastive_pos": positive, "contrastive_neg": negative}
    if h is not None:
        terms["plsm_reg"] = beta * h.pow(2).sum(-1).mean()  # PLSM: information bottleneck on the query
    return sum(terms.values()), terms


def ranks_from_distances(dist: torch.Tensor, offset: int = 0) -> torch.Tensor:
    """Rank of each row's own column ``offset + i`` among its row: #{j : dist[i, j] < dist[i, i]}; ties count as hits."""
    rows = torch.arange(dist.shape[0], device=dist.device)
    own = dist[rows, rows + offset]
    return (dist < own[:, None]).sum(dim=1)


def ranking_metrics(target: torch.Tensor, pred: torch.Tensor, chunk: int) -> dict:
    """Hits@1 and MRR of c-swm's protocol: each target ranked against every sample's prediction.

    The rows are computed ``chunk`` at a time, so 10,000 samples need chunk x 10,000 floats, not c-swm's
    10,000^2 x |z| broadcast. Distances are exact Euclidean ones (no matmul identity, which perturbs ties);
    ranking by them equals ranking by c-swm's squared distances.
    """
    ranks = []
    for i in range(0, len(target), chunk):
        dist = torch.cdist(target[i : i + chunk], pred, compute_mode="donot_use_mm_for_euclid_dist")
        ranks.append(ranks_from_distances(dist, offset=i))
    ranks = torch.cat(ranks).double()
    return {"hits_at_1": (ranks == 0).double().mean().item(), "mrr": (1.0 / (ranks + 1)).mean().item()}


@torch.no_grad()
def encode(encoder: Encoder, obs: np.ndarray, device: torch.device, batch: int = 1000) -> torch.Tensor:
    return torch.cat([encoder(torch.from_numpy(obs[i : i + batch]).to(device)) for i in range(0, len(obs), batch)])


@torch.no_grad()
def evaluate(encoder, transition, data: datasets.Episodes, horizons, device, chunk: int) -> dict:
    """c-swm's evaluation: one sample per eval episode from step 0, rolled forward with the episode's actions."""
    encoder.eval(), transition.eval()
    pred = encode(encoder, data.observations(0), device)
    actions = torch.from_numpy(data.actions).to(device)
    results = {}
    for t in range(max(horizons)):
        pred, _ = transition(pred, actions[:, t])
        if t + 1 in horizons:
            target = encode(encoder, data.observations(t + 1), device)
            results[str(t + 1)] = ranking_metrics(target, pred, chunk)
    encoder.train(), transition.train()
    return results


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def plot_hits(path: Path, evals: dict) -> None:
    """Hits@1 against horizon, one line per evaluation (in-distribution and generalization sets)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for name, res in evals.items():
        hs = sorted(res, key=int)
        ax.plot([int(h) for h in hs], [100 * res[h]["hits_at_1"] for h in hs], marker="o", label=name)
    ax.set(xlabel="prediction horizon (steps)", ylabel="Hits@1 (%)", ylim=(0, 101))
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    if args.eval_only:  # the model's shape comes from the checkpoint, not the command line
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
        for k in SHAPING_ARGS:
            setattr(args, k, ckpt["args"][k])
    epochs = args.epochs or DATA_DEFAULTS[args.env][3]
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    run_dir.mkdir(parents=True, exist_ok=True)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_dir.name, save_code=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    try:
        eval_data = load_split(args, "eval")
        train = None if args.eval_only else load_split(args, "train")
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"cwm_plsm.py: error: {err}") from None
    obs_shape, num_actions = eval_data.obs_shape, eval_data.num_actions
    encoder = Encoder(obs_shape, args.encoder, args.small_maps, args.hidden_dim, args.latent_dim).to(device)
    transition = Transition(args.latent_dim, num_actions, args.hidden_dim, args.plsm, args.query_dim).to(device)
    model_name = "plsm" if args.plsm else "cwm"
    print(f"{model_name} on {args.env}: obs {obs_shape}, {num_actions} actions, device {device}, run dir {run_dir}")

    global_step, start_time = 0, time.time()
    if args.eval_only:
        if tuple(ckpt["obs_shape"]) != obs_shape or ckpt["num_actions"] != num_actions:
            raise SystemExit(f"cwm_plsm.py: error: checkpoint was trained on obs {ckpt['obs_shape']} with "
                             f"{ckpt['num_actions']} actions; this data has obs {obs_shape} and {num_actions}")  # fmt: skip
        encoder.load_state_dict(ckpt["encoder"])
        transition.load_state_dict(ckpt["transition"])
        global_step = ckpt["global_step"]
    else:
        params = list(encoder.parameters()) + list(transition.parameters())
        optimizer = torch.optim.Adam(params, lr=args.learning_rate)
        frames = torch.from_numpy(train.frames).to(device)  # uint8; shapes' 100k transitions are 0.76 GB
        actions = torch.from_numpy(train.actions).to(device)
        E, T = train.actions.shape
        n, stack = E * T, train.stack
        print(f"training on {n} transitions ({E} episodes x {T}) for {epochs} epochs, batch {args.batch_size}")
        step, last_print = 0, time.time()
        for epoch in range(1, epochs + 1):
            order = torch.randperm(n, device=device)
            sums, count = None, 0
            for i in range(0, n, args.batch_size):
                idx = order[i : i + args.batch_size]
                e, t = idx // T, idx % T
                obs = torch.cat([stack_obs(frames, e, t, stack), stack_obs(frames, e, t + 1, stack)])
                z, z_next = encoder(obs).chunk(2)
                z_pred, h = transition(z, actions[e, t])
                neg_idx = torch.randperm(len(idx), device=device)
                loss, terms = contrastive_loss(z, z_next, z_pred, h, neg_idx, args.margin, args.beta, args.hinge)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                global_step += len(idx)
                step += 1

                terms = {"total": loss, **terms, "z_norm": z.detach().norm(dim=-1).mean()}
                if h is not None:
                    terms["h_norm"] = h.detach().norm(dim=-1).mean()  # PLSM: how much the query still carries
                sums = {k: v.detach() + (sums[k] if sums else 0) for k, v in terms.items()}
                count += 1
                if step % args.log_freq == 0 or i + args.batch_size >= n:
                    means = {k: (v / count).item() for k, v in sums.items()}  # one host sync per log interval
                    sums, count = None, 0
                    for k, v in means.items():
                        writer.add_scalar(f"stats/{k}" if k.endswith("_norm") else f"losses/{k}", v, global_step)
                    sps = int(global_step / (time.time() - start_time))
                    writer.add_scalar("charts/SPS", sps, global_step)
                    if time.time() - last_print > 10 or i + args.batch_size >= n:
                        last_print = time.time()
                        terms_str = " ".join(f"{k}={v:.4f}" for k, v in means.items())
                        print(f"epoch {epoch}/{epochs} global_step={global_step} SPS={sps} {terms_str}", flush=True)
        if args.save_model:
            torch.save({"args": asdict(args), "encoder": encoder.state_dict(), "transition": transition.state_dict(),
                        "obs_shape": list(obs_shape), "num_actions": num_actions, "global_step": global_step},
                       run_dir / "model.pt")  # fmt: skip
            print(f"model saved to {run_dir / 'model.pt'}")
    train_time = time.time() - start_time

    print(f"evaluating on {eval_data.num_episodes} eval episodes, horizons {list(args.horizons)}")
    evals = {"eval": evaluate(encoder, transition, eval_data, args.horizons, device, args.eval_chunk)}
    for k in args.eval_objects:
        data = load_split(args, "eval", present_objects=k)
        evals[f"eval_objects_{k}"] = evaluate(encoder, transition, data, args.horizons, device, args.eval_chunk)
    for sigma in args.eval_noise:
        noisy = datasets.add_pixel_noise(eval_data.frames, sigma, seed=args.data_seed + 1)
        data = datasets.Episodes(noisy, eval_data.actions, eval_data.num_actions, eval_data.stack)
        evals[f"eval_noise_{sigma}"] = evaluate(encoder, transition, data, args.horizons, device, args.eval_chunk)
    for h, res in evals["eval"].items():
        writer.add_scalar(f"eval/hits_at_1_h{h}", res["hits_at_1"], global_step)
        writer.add_scalar(f"eval/mrr_h{h}", res["mrr"], global_step)

    print(f"\n{'evaluation':<20} {'horizon':>7} {'Hits@1':>8} {'MRR':>8}")
    for name, res in evals.items():
        for h in sorted(res, key=int):
            print(f"{name:<20} {h:>7} {100 * res[h]['hits_at_1']:>7.2f}% {100 * res[h]['mrr']:>7.2f}%")
    summary = {
        "script": "cwm_plsm.py", "env": args.env, "seed": args.seed, "plsm": args.plsm, "beta": args.beta,
        "model": model_name, "global_step": global_step, "wall_time_s": time.time() - start_time,
        "sps": global_step / train_time if not args.eval_only else 0.0, "args": asdict(args), **evals,
    }  # fmt: skip
    write_json(run_dir / "summary.json", summary)
    plot_hits(run_dir / "hits_at_1.png", evals)
    print(f"wrote {run_dir / 'summary.json'} and {run_dir / 'hits_at_1.png'}")
    writer.close()
    if args.track:
        wandb.finish()
