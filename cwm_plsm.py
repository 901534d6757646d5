# docs and experiment results can be found at docs/cwm_plsm.md
"""Contrastive world model (CWM) with Parsimonious Latent Space Model dynamics: Saanum, Dayan & Schulz (2024), Sec. 4.

PLSM:  z = e(s),  h = f(z, a),  z' = z + d(h, a),  loss = contrastive (Eq. 9) + beta * ||h||^2.
CWM:   z = e(s),  z' = z + d(z, a),  loss = contrastive (Eq. 9)         (--no-plsm, the paper's baseline)
Trained on offline transitions from ``datasets.py`` and scored, as c-swm, by Hits@1 and MRR of multi-step
latent predictions ranked against every other eval sample's prediction.
"""

import atexit
import difflib
import importlib.util
import json
import math
import os
import random
import shlex
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from os.path import exists, isdir, isfile  # not Path.is_file: no traceback on a name too long for the file system
from pathlib import Path
from typing import Literal, get_args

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
    """if toggled, this experiment will be tracked with Weights and Biases (needs wandb: pip install -e '.[track]')"""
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
    """a model.pt (or a run's checkpoint.pt) of this script to evaluate with --eval-only"""
    checkpoint_freq: int = 1
    """write the whole training state to {run_dir}/checkpoint.pt every N epochs but the last, atomically (0: never)"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt (the same seed then gives the same numbers)"""
    skip_nonfinite: bool = False
    """skip a batch whose loss is not finite (charts/skipped_batches) instead of stopping; a whole epoch skipped stops"""
    progress_interval: float = 10.0
    """seconds between progress lines on the terminal (training, evaluation); 0 prints them all"""

    # Data arguments
    env: Literal["shapes", "cubes", "pong", "spaceinvaders", "dsprites", "bouncing", "movi", "heart", "wall"] = "shapes"
    """the dataset (docs/cwm_plsm.md#usage: bouncing is an action-free stand-in for MOVi-E)"""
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
    batch_size: int | None = None
    """the batch size; default 512 (the paper's Table 2), 1024 for --arch slots (c-swm's train.py)"""
    learning_rate: float | None = None
    """Adam's learning rate; default 1e-3 (the paper's Table 2), 5e-4 for --arch slots (c-swm's train.py)"""
    bf16: bool = False
    """autocast the training step's convolutions and matmuls to bfloat16; weights, Adam and the evaluation stay fp32"""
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
    hinge: Literal["prediction", "state", "next"] | None = None
    """the negative's anchor: prediction (Eq. 9; the default), state z_t (c-swm's code; --arch slots), next z_{t+1}"""
    keep: Literal["best", "final"] | None = None
    """the model evaluated and saved: after the epoch of lowest training loss (best; --arch slots) or the last (final)"""

    # Model variants (the paper's App. B, C, G, H)
    arch: Literal["flat", "slots", "hybrid"] = "flat"
    """flat: one latent vector (CWM / PLSM); slots: C-SWM's object slots and GNN (App. H); hybrid: App. G"""
    bottleneck: Literal["l2", "topk", "z-l2"] = "l2"
    """PLSM's bottleneck: l2 = beta ||h||^2 (the paper); topk = h's --topk largest entries; z-l2 = beta ||z||^2 (App. C)"""
    topk: int = 15
    """entries of h kept by --bottleneck topk (App. C: 15)"""
    dynamics_weight_decay: float = 0.0
    """Adam weight decay on the dynamics MLP d alone (App. C's control)"""
    z_l1: float = 0.0
    """weight of an L1 penalty on z (App. B's latent-norm baseline, with --no-plsm)"""
    z_l2: float = 0.0
    """weight of a squared-L2 penalty on z (App. B's latent-norm baseline, with --no-plsm)"""
    hybrid_split: float = 0.5
    """--arch hybrid: the fraction of z that is parsimonious (z1, the first entries)"""
    extractor: Literal["auto", "small", "medium", "large"] = "auto"
    """--arch slots: C-SWM's object extractor; auto: small for shapes, large for cubes, medium for Atari, else small"""
    num_slots: int | None = None
    """--arch slots: slots K; default: the objects (grid worlds), 3 (Atari, c-swm), 4 (dsprites, bouncing)"""
    slot_dim: int | None = None
    """--arch slots: latent size per slot; default 2, and 4 for Atari (c-swm)"""
    copy_action: bool | None = None
    """--arch slots: every slot gets the whole action (--copy-action True / False); default True unless actions name objects"""

    # PLSM specific arguments
    plsm: bool = True  # PLSM: on by default; --no-plsm is the baseline
    """PLSM dynamics z' = z + d(f(z, a), a) with beta * ||h||^2; --no-plsm is the CWM baseline z' = z + d(z, a)"""
    beta: float = 0.1  # PLSM: the weight of beta * ||h||^2
    """weight of the PLSM regulariser beta * ||h||^2"""
    query_dim: int = 50  # PLSM: the size of h
    """|h|, the query network's output size"""

    # Evaluation arguments
    horizons: tuple[int, ...] = (1, 5, 10)
    """prediction horizons to score"""
    eval_objects: tuple[int, ...] = ()
    """also score scenes with only k objects present (shapes / cubes; the paper: 1 to 7)"""
    eval_noise: tuple[float, ...] = ()
    """also score eval images with Gaussian pixel noise of these sigmas, pixels in [0, 1] (the paper: 0.1 0.2, dsprites)"""
    eval_chunk: int = 512
    """eval episodes encoded and rolled forward at once, and rows of the distance matrix ranked at once"""
    log_freq: int = 20
    """training steps between logged losses"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/cwm_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294967295]", "data_seed": "[0, 4294967294]",  # numpy seeds are < 2^32; the eval set's adds 1
    "beta": "[0, inf)",  # PLSM: the penalty's weight
    "margin": "(0, inf)",  # at 0 the hinge max(0, margin - d) is always 0: no negative term
    "num_objects": "[1, 24]", "eval_objects": "[1, 24]",  # objects on the 5x5 grid
    "eval_episodes": "[2, inf)",  # a ranking needs another sample to rank against
    "eval_noise": "[0, 1]",  # pixel values are in [0, 1]; beyond sigma 1 the clipped image is noise alone
    "horizons": "[1, 10]",  # eval episodes have 10 steps
    "hybrid_split": "(0, 1)", "checkpoint_freq": "[0, inf)", "progress_interval": "[0, inf)",
    "train_episodes": "[1, inf)", "epochs": "[1, inf)", "batch_size": "[1, inf)", "learning_rate": "(0, inf)",
    "small_maps": "[1, inf)", "hidden_dim": "[1, inf)", "latent_dim": "[1, inf)", "topk": "[1, inf)",
    "dynamics_weight_decay": "[0, inf)", "z_l1": "[0, inf)", "z_l2": "[0, inf)", "num_slots": "[1, inf)",
    "slot_dim": "[1, inf)", "query_dim": "[1, inf)", "eval_chunk": "[1, inf)", "log_freq": "[1, inf)",
}  # fmt: skip
# what a --resume may change (the rest must equal the checkpoint's), and what --eval-only takes from the command line
# (the model's shape comes from the file)
RESUME_MAY_CHANGE = (
    "exp_name torch_deterministic cuda track wandb_project_name wandb_entity run_dir save_model eval_only checkpoint "
    "checkpoint_freq resume skip_nonfinite progress_interval data_dir eval_episodes epochs horizons eval_objects "
    "eval_noise eval_chunk log_freq"
).split()
EVAL_FROM_CLI = [*RESUME_MAY_CHANGE] + (
    "seed data_seed train_episodes batch_size learning_rate bf16 margin hinge keep beta dynamics_weight_decay z_l1 z_l2 "
    "dsprites_path movi_dir"
).split()
MODEL_KEYS = EVAL_KEYS = ("args", "encoder", "transition", "obs_shape", "num_actions")  # model.pt; --eval-only reads it
COUNTERS = ("epoch", "global_step", "step", "skipped", "best", "train_time")  # the training loop's state
STATE_KEYS = (*MODEL_KEYS, "optimizer", "rng", *COUNTERS)  # checkpoint.pt (--checkpoint-freq), for --resume

# (train episodes, train transitions per episode, eval episodes, default epochs); eval episodes have 10 transitions
DATA_DEFAULTS = {"shapes": (1000, 100, 10000, 100), "cubes": (1000, 100, 10000, 100), "pong": (1000, 10, 100, 200),
                 "spaceinvaders": (1000, 10, 100, 200), "dsprites": (1000, 100, 10000, 100), "bouncing": (1000, 20, 1000, 100),
                 "movi": (None, 20, None, 100), "heart": (1000, 20, 1000, 100), "wall": (1000, 20, 1000, 100)}  # fmt: skip
# (frame shape (C, H, W), frames stacked per observation, actions; None: 4 per object) of datasets.py's sets, for the
# memory estimate made before generating them (tests/test_cwm.py checks it against the data)
DATA_SHAPES = {"shapes": ((3, 50, 50), 1, None), "cubes": ((3, 50, 50), 1, None), "pong": ((3, 50, 50), 2, 6),
               "spaceinvaders": ((3, 50, 50), 2, 6), "dsprites": ((3, 64, 64), 1, 32), "bouncing": ((3, 64, 64), 4, 0),
               "movi": ((3, 64, 64), 4, 0), "heart": ((3, 48, 48), 1, 9), "wall": ((3, 40, 40), 1, 4)}  # fmt: skip
EVAL_LENGTH = 10
ENVS = get_args(Args.__annotations__["env"])
EVAL_COST = 1.0  # an eval episode's time in training transitions, for the run's ETA before evaluation (docs)
# The training settings each --arch defaults to: the paper's Table 2 for the flat models; c-swm's train.py for
# C-SWM, and for PLSM on C-SWM too, since App. H builds it on C-SWM (c-swm's hinge, lr, batch, kept model)
ARCH_DEFAULTS = {
    "flat": dict(learning_rate=1e-3, batch_size=512, hinge="prediction", keep="final"),
    "hybrid": dict(learning_rate=1e-3, batch_size=512, hinge="prediction", keep="final"),
    "slots": dict(learning_rate=5e-4, batch_size=1024, hinge="state", keep="best"),
}


def resolve_defaults(args: Args) -> Args:
    """Fill the per-arch and per-dataset defaults where no value was passed, so that a saved model records them."""
    atari, grid = args.env in ("pong", "spaceinvaders"), args.env in ("shapes", "cubes")
    defaults = {**ARCH_DEFAULTS[args.arch], "num_slots": args.num_objects if grid else 3 if atari else 4}
    defaults.update(slot_dim=4 if atari else 2, copy_action=not grid and args.env != "dsprites")
    for name, value in defaults.items():
        setattr(args, name, value if getattr(args, name) is None else getattr(args, name))
    if args.extractor == "auto":
        args.extractor = {"shapes": "small", "cubes": "large"}.get(args.env, "medium" if atari else "small")
    return args


def model_name(args: Args) -> str:
    """The ``model`` of summary.json: cwm, plsm, cswm, cswm-plsm, hybrid, or an ablation's name."""
    if args.arch != "flat":
        return {"slots": "cswm-plsm" if args.plsm else "cswm", "hybrid": "hybrid"}[args.arch]
    name = {"l2": "plsm", "topk": "plsm-topk", "z-l2": "plsm-noquery"}[args.bottleneck] if args.plsm else "cwm"
    name += "-wd" if args.plsm and args.dynamics_weight_decay else ""
    return name + ("-l1" if args.z_l1 else "") + ("-l2" if args.z_l2 else "")


# ENV LOGIC: the offline datasets of datasets.py
def data_shape(args: Args) -> tuple[tuple, int, tuple, tuple]:
    """(obs shape, actions, (train episodes, bytes each), (eval episodes, bytes each)) of the data, before it exists."""
    (c, h, w), stack, actions = DATA_SHAPES[args.env]
    train_n, train_len, eval_n, _ = DATA_DEFAULTS[args.env]
    train_n, eval_n = args.train_episodes or train_n, args.eval_episodes or eval_n
    if args.env == "movi":  # one episode per video folder, at most
        videos = [sum(p.is_dir() for p in Path(args.movi_dir, s).iterdir()) for s in ("train", "validation")]
        train_n, eval_n = min(train_n or videos[0], videos[0]), min(eval_n or videos[1], videos[1])
    actions = 4 * args.num_objects if actions is None else actions
    return (c * stack, h, w), actions, (train_n, (train_len + stack) * c * h * w), (eval_n, (EVAL_LENGTH + stack) * c * h * w)


def load_split(args: Args, split: str, present_objects: int | None = None) -> datasets.Episodes:
    """The training or eval set of ``args.env``, from the cache or freshly generated; a bad data file or folder stops
    with one line naming its flag."""
    train_n, train_len, eval_n, _ = DATA_DEFAULTS[args.env]
    train = split == "train"
    n = args.train_episodes if train else args.eval_episodes
    kw = dict(num_episodes=n or (train_n if train else eval_n), episode_length=train_len if train else EVAL_LENGTH)
    kw.update(seed=args.data_seed if train else args.data_seed + 1, data_dir=args.data_dir)
    try:
        if args.env in ("shapes", "cubes"):
            return getattr(datasets, args.env)(num_objects=args.num_objects, present_objects=present_objects, **kw)
        if args.env in ("pong", "spaceinvaders"):
            return datasets.atari(args.env, **kw)
        if args.env == "dsprites":
            return datasets.dsprites(dsprites_path=args.dsprites_path, **kw)
        if args.env in ("bouncing", "heart", "wall"):
            return getattr(datasets, args.env)(**kw)
        data = datasets.movi(args.movi_dir, "train" if train else "validation", kw["episode_length"], data_dir=args.data_dir)
    except (FileNotFoundError, ValueError) as err:  # datasets.py's messages about a file start with its path
        fail({"dsprites": f"--dsprites-path {err}", "movi": f"--movi-dir {err}"}.get(args.env, str(err)))
    except MemoryError as err:  # numpy's "Unable to allocate ..."
        fail(f"{err} (--train-episodes / --eval-episodes too large for this machine?)")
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


def output_shape(cnn: nn.Module, obs_shape: tuple) -> torch.Size:
    """The CNN's output shape for one observation, probed in eval mode: BatchNorm's statistics stay at their init."""
    with torch.no_grad():
        out = cnn.eval()(torch.zeros(1, *obs_shape))
    cnn.train()
    return out.shape[1:]


def conv_input(obs: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """uint8 frames -> floats in [0, 1], channels_last (NHWC) on the CPU where that is faster; the values are the same"""
    if channels_last and obs.device.type == "cpu":
        obs = obs.contiguous(memory_format=torch.channels_last)  # on the uint8 frames: a quarter of the bytes to move
    return obs.float() / 255.0


class Encoder(nn.Module):
    """z = e(s): a CNN over the (stacked) frames, then an MLP to |z|."""

    def __init__(self, obs_shape: tuple, kind: str, small_maps: int, hidden: int, latent_dim: int):
        super().__init__()
        if kind == "cnn":  # the paper's App. J.2 CNN: four 3x3 convolutions of 32 maps, the first of stride 2
            layers = [nn.Conv2d(obs_shape[0], 32, 3, stride=2), nn.ReLU()]
            for _ in range(3):
                layers += [nn.Conv2d(32, 32, 3), nn.ReLU()]
            self.cnn = nn.Sequential(*layers)
        else:  # c-swm's small object extractor: one 10x10 patch per grid cell
            self.cnn = object_extractor("small", obs_shape[0], small_maps)
        self.mlp = mlp(output_shape(self.cnn, obs_shape).numel(), latent_dim, hidden)
        self.channels_last = kind == "cnn"  # faster for the 3x3 CNN on the CPU, slower for the 10x10 patches (docs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.cnn(conv_input(obs, self.channels_last)).flatten(1))


def one_hot(a: torch.Tensor, num_actions: int, like: torch.Tensor) -> torch.Tensor:
    """One-hot actions; an empty vector for action-free data (num_actions = 0)."""
    return F.one_hot(a, num_actions).to(like.dtype) if num_actions else like.new_zeros(len(a), 0)


def keep_topk(h: torch.Tensor, k: int) -> torch.Tensor:
    """App. C's top-k bottleneck: keep each row's k entries of largest magnitude, zero the rest."""
    return h * torch.zeros_like(h).scatter_(-1, h.abs().topk(k, dim=-1).indices, 1.0)


class Transition(nn.Module):
    """Residual dynamics on a flat latent. Returns the predicted next latent and the query h (None without one).

    flat + --no-plsm (CWM):   z' = z + d(z, a)
    flat + --plsm (PLSM):     h = f(z, a), z' = z + d(h, a); --bottleneck topk keeps h's top-k entries
    --bottleneck z-l2:        no query network, z' = z + d(z, a), the penalty falls on z (an ablation)
    hybrid (App. G):          h = f(z, a), z1' = z1 + d2(h, a), z2' = z2 + d1(z1, z2, a)
    """

    def __init__(self, latent_dim, num_actions, hidden, plsm, query_dim, bottleneck="l2", topk=15, hybrid_split=None):
        super().__init__()
        self.num_actions = num_actions  # 0 for action-free data: h = f(z), delta = d(h)
        self.topk = topk if bottleneck == "topk" else None  # PLSM: App. C's top-k bottleneck, or none
        self.query, self.free_dynamics = None, None  # PLSM: the query network and the hybrid's free half, if any
        n1 = latent_dim if hybrid_split is None else round(hybrid_split * latent_dim)  # PLSM: the hybrid's parsimonious z1
        if hybrid_split is not None:  # PLSM: the hybrid's unconstrained half, which never sees h
            self.free_dynamics = mlp(latent_dim + num_actions, latent_dim - n1, hidden)  # PLSM: d1(z1, z2, a)
        if plsm and bottleneck != "z-l2":  # PLSM: the query network and the dynamics on h
            self.query = mlp(latent_dim + num_actions, query_dim, hidden)  # PLSM: query network h = f(z, a)
            self.dynamics = mlp(query_dim + num_actions, n1, hidden)  # PLSM: delta = d(h, a)
        else:
            self.dynamics = mlp(latent_dim + num_actions, latent_dim, hidden)  # delta = d(z, a)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        za = torch.cat([z, one_hot(a, self.num_actions, z)], dim=-1)
        if self.query is None:  # PLSM: the baseline's z + d(z, a) ends here
            return z + self.dynamics(za), None
        h = self.query(za)  # PLSM: h = f(z, a)
        if self.topk is not None:  # PLSM: App. C's ablation
            h = keep_topk(h, self.topk)  # PLSM: App. C's alternative bottleneck
        delta = self.dynamics(torch.cat([h, za[:, z.shape[1] :]], dim=-1))  # PLSM: delta = d(h, a)
        if self.free_dynamics is not None:  # PLSM: App. G's hybrid
            delta = torch.cat([delta, self.free_dynamics(za)], dim=-1)  # PLSM: hybrid, [z1 + d2(h, a), z2 + d1(z, a)]
        return z + delta, h


def object_extractor(kind: str, channels: int, num_slots: int) -> nn.Sequential:
    """C-SWM's object extractors: one sigmoid feature map per slot."""
    if kind == "small":  # one 10x10 patch per grid cell: 50x50 -> 5x5
        layers = [nn.Conv2d(channels, 32, 10, stride=10), nn.BatchNorm2d(32), nn.ReLU(), nn.Conv2d(32, num_slots, 1)]
    elif kind == "medium":  # 50x50 -> 10x10
        layers = [nn.Conv2d(channels, 32, 9, padding=4), nn.BatchNorm2d(32), nn.LeakyReLU()]
        layers.append(nn.Conv2d(32, num_slots, 5, stride=5))
    else:  # large: full resolution
        layers = []
        for c in (channels, 32, 32):
            layers += [nn.Conv2d(c, 32, 3, padding=1), nn.BatchNorm2d(32), nn.ReLU()]
        layers.append(nn.Conv2d(32, num_slots, 3, padding=1))
    return nn.Sequential(*layers, nn.Sigmoid())


class SlotEncoder(nn.Module):
    """C-SWM's encoder: an object extractor, then one MLP shared across slots, from each map to a slot latent."""

    def __init__(self, obs_shape: tuple, extractor: str, num_slots: int, slot_dim: int, hidden: int):
        super().__init__()
        self.cnn = object_extractor(extractor, obs_shape[0], num_slots)
        self.mlp = mlp(output_shape(self.cnn, obs_shape)[1:].numel(), slot_dim, hidden)
        self.channels_last = extractor != "small"  # as in Encoder: faster for the medium and large extractors

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.cnn(conv_input(obs, self.channels_last)).flatten(2))  # (B, K, D)


class SlotTransition(nn.Module):
    """C-SWM's transition GNN on a fully connected graph of slots, with PLSM's query per slot (App. H).

    C-SWM:  m_k = sum_{j != k} edge(z_k, z_j),  z_k' = z_k + node(z_k, m_k, a_k)
    PLSM:   h_k = f(z_k, m_k, a_k),              z_k' = z_k + d(h_k, a_k),  with beta * ||h||^2 over all slots
    a_k is slot k's part of the one-hot action (grid worlds: object a // 4), or the whole action with copy_action.
    With one slot there are no edges and the messages are zero (c-swm's code crashes there).
    """

    def __init__(self, slot_dim, num_actions, num_slots, hidden, plsm, copy_action):
        super().__init__()
        self.num_slots, self.copy_action, self.num_actions = num_slots, copy_action, num_actions
        self.slot_actions = num_actions if copy_action else num_actions // num_slots
        self.edge = mlp(2 * slot_dim, hidden, hidden)
        node_in = slot_dim + hidden + self.slot_actions
        self.query = mlp(node_in, slot_dim, hidden) if plsm else None  # PLSM: h_k = f(z_k, m_k, a_k), |h_k| = |z_k|
        if plsm:  # PLSM: the node update sees only h_k and a_k
            self.dynamics = mlp(slot_dim + self.slot_actions, slot_dim, hidden)  # PLSM: d(h_k, a_k) is the node update
        else:
            self.dynamics = mlp(node_in, slot_dim, hidden)  # C-SWM's node MLP on (z_k, m_k, a_k)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        B, K, D = z.shape
        a = one_hot(a, self.num_actions, z)
        a = a[:, None].expand(B, K, -1) if self.copy_action else a.view(B, K, self.slot_actions)
        # c-swm's edge list: the K (K - 1) ordered pairs (k, j != k), k-major, so that k's messages are contiguous
        m = torch.arange(K - 1, device=z.device)
        k = torch.arange(K, device=z.device)[:, None]
        rows, cols = k.expand(K, K - 1).reshape(-1), (m + (m >= k)).reshape(-1)  # j = m, skipping m = k
        last = self.edge[-1]
        if K > 1:  # the edge MLP's last layer is affine: sum_j last(x_kj) = last(sum_j x_kj) + (K - 2) b, so the sum
            # moves before it and that layer runs on K rows per sample, not K (K - 1)
            x = self.edge[:-1](torch.cat([z[:, rows], z[:, cols]], dim=-1)).view(B, K, K - 1, -1).sum(dim=2)
            messages = last(x) + (K - 2) * last.bias
        else:
            messages = z.new_zeros(B, K, last.out_features)
        x = torch.cat([z, messages, a], dim=-1)
        if self.query is None:  # PLSM: C-SWM's node update ends here
            return z + self.dynamics(x), None
        h = self.query(x)  # PLSM: h_k = f(z_k, m_k, a_k)
        return z + self.dynamics(torch.cat([h, a], dim=-1)), h  # PLSM: z_k' = z_k + d(h_k, a_k)


def xavier_conv_init(module: nn.Module) -> None:
    """c-swm's ``utils.weights_init``: Xavier-uniform convolution weights and zero biases (other layers untouched)."""
    if isinstance(module, nn.Conv2d):
        nn.init.xavier_uniform_(module.weight)
        nn.init.zeros_(module.bias)


def build_model(args: Args, obs_shape: tuple, num_actions: int, device: torch.device):
    """The encoder and transition model that ``args`` describe."""
    if args.arch == "slots":  # check_args made sure that, without --copy-action, the actions split over the slots
        encoder = SlotEncoder(obs_shape, args.extractor, args.num_slots, args.slot_dim, args.hidden_dim)
        encoder.apply(xavier_conv_init)  # as c-swm's train.py
        transition = SlotTransition(args.slot_dim, num_actions, args.num_slots, args.hidden_dim, args.plsm, args.copy_action)
    else:
        encoder = Encoder(obs_shape, args.encoder, args.small_maps, args.hidden_dim, args.latent_dim)
        split = args.hybrid_split if args.arch == "hybrid" else None
        dims = (args.latent_dim, num_actions, args.hidden_dim)
        transition = Transition(*dims, args.plsm, args.query_dim, args.bottleneck, args.topk, split)
    return encoder.to(device), transition.to(device)


def check_memory(args: Args, device: torch.device) -> None:
    """Stop with one line naming the flag to lower where the parameters (with gradients and Adam's moments in training)
    and the datasets exceed the machine's memory (a GPU's: the model and the training set); else print the estimate."""
    obs_shape, num_actions, (train_n, train_each), (eval_n, eval_each) = data_shape(args)
    with torch.random.fork_rng(devices=[]), torch.device("meta"):  # before any data or weights exist, and no RNG draw
        params = sum(
            p.numel() for m in build_model(args, obs_shape, num_actions, torch.device("meta")) for p in m.parameters()
        )
    model, train = params * 4 * (1 if args.eval_only else 4), 0 if args.eval_only else train_n * train_each
    sets = 2 if args.eval_objects or args.eval_noise else 1  # the eval set, and one generalization set at a time
    evals, gib, host = eval_n * eval_each * sets, 2.0**30, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    line = (
        f"{params / 1e6:.2f}M parameters, {model / gib:.2f} GiB{'' if args.eval_only else ' with gradients and Adam'}; "
        f"datasets {(train + evals) / gib:.2f} GiB in memory (train {train / gib:.2f}, eval {evals / gib:.2f})"
    )
    gpu = torch.cuda.get_device_properties(device).total_memory if device.type == "cuda" else math.inf
    for where, have, need in (("this machine", host, model + train + evals), ("the GPU", gpu, model + train)):
        if need <= have:
            continue
        if model >= max(train, evals):
            lower = f"lower --hidden-dim (now {args.hidden_dim}) or --latent-dim"
        elif train >= evals:  # the training set dominates: how many of its episodes fit beside the rest
            fit = int((have - need + train) // train_each)
            lower = f"lower --train-episodes (now {train_n}" + (f"; at most {fit} fit)" if fit >= 1 else ")")
        else:
            fit = int((have - need + evals) // (eval_each * sets))
            lower = f"lower --eval-episodes (now {eval_n}" + (f"; at most {fit} fit)" if fit >= 2 else ")")
        fail(f"the run needs about {need / gib:.1f} GiB ({line}), more than {where} has ({have / gib:.1f} GiB): {lower}")
    print(f"memory: {line}; this machine has {host / gib:.1f} GiB")


# Losses and the update
def contrastive_loss(z, z_next, z_pred, neg_idx, margin: float, hinge: str, energy_scale: float = 1.0) -> dict:
    """Eq. 9's terms: ||z' - z_pred||^2 and max(0, margin - ||z_neg - anchor||^2), negatives z_t[neg_idx] (c-swm's).
    Squared norms are summed over the latent (all slots), averaged over the batch, times ``energy_scale`` (1 for flat
    latents; c-swm's 0.5 / sigma^2 / K with sigma = 0.5 for K slots)."""
    energy = lambda x: energy_scale * x.pow(2).flatten(1).sum(-1)
    anchor = {"prediction": z_pred, "state": z, "next": z_next}[hinge]  # Eq. 9, c-swm's code, c-swm's paper
    pos, neg = energy(z_pred - z_next).mean(), F.relu(margin - energy(z[neg_idx] - anchor)).mean()
    return {"contrastive_pos": pos, "contrastive_neg": neg}


def regularizers(z: torch.Tensor, h: torch.Tensor | None, args: Args) -> dict:
    """The penalty terms: PLSM's beta ||h||^2 (or its ablations) and the latent-norm baselines on z."""
    terms = {}
    if args.plsm and h is not None and args.bottleneck == "l2":  # PLSM: the paper's penalty
        terms["plsm_reg"] = args.beta * h.pow(2).flatten(1).sum(-1).mean()  # PLSM: information bottleneck on h
    if args.plsm and args.bottleneck == "z-l2":  # PLSM: App. C's no-query ablation
        terms["plsm_reg"] = args.beta * z.pow(2).flatten(1).sum(-1).mean()  # PLSM: ablation, the penalty on z
    if args.z_l1:
        terms["z_l1"] = args.z_l1 * z.abs().flatten(1).sum(-1).mean()
    if args.z_l2:
        terms["z_l2"] = args.z_l2 * z.pow(2).flatten(1).sum(-1).mean()
    return terms


def step_losses(encoder, transition, obs, next_obs, actions, neg_idx, args: Args, energy_scale: float):
    """One training batch's loss terms: ``(terms, z, h)``. The encoder runs on obs and then on next_obs, in two passes
    as c-swm's ``contrastive_loss`` does: in train mode each BatchNorm normalises each with its own batch statistics."""
    dtype = next(encoder.parameters()).dtype
    with torch.autocast(obs.device.type, dtype=torch.bfloat16, enabled=args.bf16):  # the loss terms below stay fp32
        z, z_next = encoder(obs).to(dtype), encoder(next_obs).to(dtype)
        z_pred, h = transition(z, actions)  # PLSM: h, the query (None with --no-plsm)
    z_pred, h = z_pred.to(dtype), None if h is None else h.to(dtype)  # PLSM: h in the loss dtype
    terms = contrastive_loss(z, z_next, z_pred, neg_idx, args.margin, args.hinge, energy_scale)
    return {**terms, **regularizers(z, h, args)}, z, h


def make_optimizer(encoder: nn.Module, transition: nn.Module, args: Args) -> torch.optim.Adam:
    """Adam over every parameter; --dynamics-weight-decay applies to the dynamics MLP d alone (App. C)."""
    dynamics = list(transition.dynamics.parameters())
    rest = [p for p in [*encoder.parameters(), *transition.parameters()] if all(p is not q for q in dynamics)]
    groups = [{"params": rest, "weight_decay": 0.0}, {"params": dynamics, "weight_decay": args.dynamics_weight_decay}]
    return torch.optim.Adam(groups, lr=args.learning_rate)


def keep_best(best: dict | None, epoch: int, epoch_loss: float, encoder: nn.Module, transition: nn.Module) -> dict | None:
    """c-swm's train.py rule: keep the model after an epoch whose mean training loss is below every earlier epoch's
    (c-swm divides the same sum by the dataset's size, a constant). An epoch with no finite loss is never kept."""
    if math.isfinite(epoch_loss) and (best is None or epoch_loss < best["loss"]):
        copy = lambda m: {k: v.detach().clone() for k, v in m.state_dict().items()}  # no change with further training
        return {"epoch": epoch, "loss": epoch_loss, "encoder": copy(encoder), "transition": copy(transition)}
    return best


# Evaluation
def squared_distances(target: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """c-swm's ``pairwise_distance_matrix`` entries for paired rows: sum_d (target - pred)^2, no square root."""
    return (target - pred).pow(2).sum(-1)


def ranks(target: torch.Tensor, pred: torch.Tensor, chunk: int, progress=None, label: str = "") -> torch.Tensor:
    """c-swm's rank of each target's own prediction among every sample's, #{j : d_ij < d_ii} with squared distances
    d (ties go to the match; NaN: the worst rank), ``chunk`` rows at a time. A float32 ``cdist`` brackets the ranks
    fast; a pair within its rounding error of the row's own (its square root merges them into ties) is decided by
    the squared distance."""
    own = squared_distances(target, pred)
    tol = 4 * target.shape[1] * torch.finfo(target.dtype).eps  # > twice cdist's and the squared sum's relative error
    out, start = [], time.time()
    for i in range(0, len(target), chunk):
        if i and progress is not None and progress.due():
            progress.report(f"{label}: ranked {i}/{len(target)} rows,", i, len(target), start)
        dist = torch.cdist(target[i : i + chunk], pred, compute_mode="donot_use_mm_for_euclid_dist")
        rows = torch.arange(len(dist), device=dist.device)
        own_dist = dist[rows, rows + i][:, None]
        near = (dist - own_dist).abs() <= tol * own_dist
        rank = ((dist < own_dist) & ~near).sum(dim=1)
        r, j = near.nonzero(as_tuple=True)
        step = max(1, 2**22 // target.shape[1])  # bounds memory where many pairs are near (a collapsed encoder: all)
        for k in range(0, len(r), step):
            rk, jk = r[k : k + step], j[k : k + step]
            rank.index_add_(0, rk, (squared_distances(target[i + rk], pred[jk]) < own[i + rk]).long())
        out.append(rank)
    out = torch.cat(out)
    out[torch.isnan(target).any(1) | torch.isnan(pred).any(1)] = len(pred)  # c-swm's ranking would count a NaN a hit
    return out


def ranking_metrics(target: torch.Tensor, pred: torch.Tensor, chunk: int, progress=None, label: str = "") -> dict:
    """Hits@1 and MRR of c-swm's protocol, from ``ranks``."""
    r = ranks(target, pred, chunk, progress, label).double()
    return {"hits_at_1": (r == 0).double().mean().item(), "mrr": (1.0 / (r + 1)).mean().item()}


@torch.no_grad()
def evaluate(encoder, transition, data: datasets.Episodes, horizons, device, chunk: int, progress=None, name="eval"):
    """c-swm's evaluation: one sample per eval episode from step 0, rolled forward with the episode's actions,
    ``chunk`` episodes at a time (memory does not grow with the eval set; BatchNorm's running statistics make the
    chunks' latents those of one pass)."""
    encoder.eval(), transition.eval()
    horizons = sorted(set(horizons))
    preds, targets, start = {h: [] for h in horizons}, {h: [] for h in horizons}, time.time()
    for i in range(0, data.num_episodes, chunk):
        if i and progress is not None:
            progress.eval_rate = i / (time.time() - start)  # the run's ETA counts the sets to come at this rate
            if progress.due():
                progress.report(f"{name}: rolled out {i}/{data.num_episodes} episodes,", i, data.num_episodes, start)
        part = datasets.Episodes(data.frames[i : i + chunk], data.actions[i : i + chunk], data.num_actions, data.stack)
        pred = encoder(torch.from_numpy(part.observations(0)).to(device))
        actions = torch.from_numpy(part.actions).to(device)
        for t in range(horizons[-1]):
            pred, _ = transition(pred, actions[:, t])
            if t + 1 in preds:
                preds[t + 1].append(pred.flatten(1))
                targets[t + 1].append(encoder(torch.from_numpy(part.observations(t + 1)).to(device)).flatten(1))
    encoder.train(), transition.train()
    metrics = lambda h: ranking_metrics(torch.cat(targets[h]), torch.cat(preds[h]), chunk, progress, f"{name} horizon {h}")
    return {str(h): metrics(h) for h in horizons}


def eval_sets(args: Args, eval_data: datasets.Episodes, progress):
    """(name, data) of every evaluation, each announced with the run's ETA: the eval set, --eval-objects, --eval-noise."""
    sets = [("eval", f"on {eval_data.num_episodes} eval episodes, horizons {list(args.horizons)}", None)]
    sets += [(f"eval_objects_{k}", f"with {k} of {args.num_objects} objects present", k) for k in args.eval_objects]
    sets += [(f"eval_noise_{s}", f"with pixel noise sigma {s}", s) for s in args.eval_noise]
    for name, what, x in sets:
        print(f"evaluating {what}, run ETA {progress.run_eta(0.0)}", flush=True)
        data = eval_data
        if name.startswith("eval_objects"):
            data = load_split(args, "eval", present_objects=x)
        elif name.startswith("eval_noise"):
            noisy = datasets.add_pixel_noise(eval_data.frames, x, seed=args.data_seed + 1)
            data = datasets.Episodes(noisy, eval_data.actions, eval_data.num_actions, eval_data.stack)
        progress.eval_left -= data.num_episodes  # from here: the episodes of the sets after the one in progress
        yield name, data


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
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------------------------
# Run plumbing: argument checks, checkpoints and resume, RNG state, progress, the machine record, outputs
# ----------------------------------------------------------------------------------------------------------------------
SCRIPT = Path(__file__).name
OLDER = f"not a checkpoint of this version of {SCRIPT} (made by another script or an older version)"


def fail(message: str):
    raise SystemExit(f"{SCRIPT}: error: {message}")


def out_of_bounds(args: Args) -> list[str]:
    """One message for each numeric flag outside its BOUNDS interval, or not finite (NaN fails every comparison)."""
    problems = []
    for name, interval in BOUNDS.items():
        low, high = (float(end) for end in interval[1:-1].split(","))
        values = getattr(args, name)
        for value in values if isinstance(values, tuple) else () if values is None else (values,):  # None: resolved later
            above = low < value if interval[0] == "(" else low <= value
            below = value < high if interval[-1] == ")" else value <= high
            if not (above and below and math.isfinite(value)):
                kind = "a finite number" if isinstance(value, float) else "an integer"
                problems.append(f"--{name.replace('_', '-')} must be {kind} in {interval}, got {value}")
    return problems


def check_env_flag(argv: list[str]) -> None:
    """An --env outside the datasets in one line with the closest names (tyro's refusal is a box of usage text)."""
    given = [a.split("=", 1)[1] for a in argv if a.startswith("--env=")] + [b for a, b in zip(argv, argv[1:]) if a == "--env"]
    key = {e.lower().replace("_", "").replace("-", ""): e for e in ENVS}  # case, "_" and "-" do not count
    for env in (e for e in given if e not in ENVS):
        close = difflib.get_close_matches(env.lower().replace("_", "").replace("-", ""), key, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(key[c] for c in close)}?" if close else ""
        fail(f"--env {env} is not a dataset of {SCRIPT}{hint} (every choice: python {SCRIPT} --help, docs/cwm_plsm.md#usage)")


def path_problem(path: Path, probe: bool = True) -> str | None:
    """Why nothing can be created under ``path`` (None: it can): a file in the way, or (probe) a test folder's errno."""
    existing = next(p for p in (path, *path.parents) if os.path.exists(p))  # os.path: no raise on a name too long
    if not existing.is_dir():
        return f"{'it' if existing == path else existing} is a file, not a directory"
    try:
        if probe:
            os.rmdir(tempfile.mkdtemp(prefix=".plsm_write_test_", dir=existing))
    except OSError as err:
        return f"cannot create files in {existing} ({err.strerror or err})"


def check_args(args: Args) -> None:
    """Stop with one clear line on bad input, before any work is done. Run before and after resolve_defaults."""
    if problems := out_of_bounds(args):  # the checks below assume every value is in range
        fail("; ".join(problems))
    grid, hybrid, slots = args.env in ("shapes", "cubes"), args.arch == "hybrid", args.arch == "slots"
    # --copy-action False: the objects the actions name (grid worlds: a // 4, dsprites: a // 8; else none)
    objects = (args.num_objects if grid else 4 if args.env == "dsprites" else 0) if args.copy_action is False else None
    dsprites, movi = args.dsprites_path and Path(args.dsprites_path), args.movi_dir and Path(args.movi_dir)
    dsprites_why = dsprites and not isfile(dsprites) and ("is a directory" if isdir(dsprites) else "does not exist")
    movi_why = args.env == "movi" and movi and not all(isdir(movi / split) for split in ("train", "validation"))
    movi_why = movi_why and (
        "does not exist" if not exists(movi) else "is a file" if isfile(movi) else "lacks train/ or validation/"
    )
    data_dir = args.data_dir or datasets.default_data_dir()
    data_why, run_why = path_problem(Path(data_dir), probe=False), args.run_dir and path_problem(Path(args.run_dir))
    split_range = f"({0.5 / args.latent_dim:.4g}, {1 - 0.5 / args.latent_dim:.4g}) with --latent-dim {args.latent_dim}"
    no_wandb = args.track and importlib.util.find_spec("wandb") is None
    frames = "train/ and validation/ folders of exported MOVi-E frames, train/<video>/<frame>.png"
    checks = [
        (not args.horizons, "--horizons needs at least one horizon in [1, 10]"),
        (args.eval_objects and not grid, f"--eval-objects needs --env shapes or cubes, got {args.env}"),
        (
            max(args.eval_objects, default=1) > args.num_objects,
            f"--eval-objects must be in [1, --num-objects={args.num_objects}]",
        ),
        (
            dsprites_why,
            f"--dsprites-path {dsprites}: {dsprites_why}; give dsprites_ndarray_*.npz (or none: procedural sprites)",
        ),
        (args.env == "movi" and not movi, f"--env movi needs --movi-dir with {frames} (without MOVi-E: --env bouncing)"),
        (movi_why, f"--movi-dir {movi}: {movi_why}; it needs {frames}"),
        (data_why, f"--data-dir {data_dir}: {data_why}"),
        (args.topk > args.query_dim, f"--topk must be in [1, --query-dim={args.query_dim}], got {args.topk}"),
        (hybrid and not args.plsm, "--arch hybrid is PLSM on half of z; its baseline is --arch flat --no-plsm"),
        (
            hybrid and not 0 < round(args.hybrid_split * args.latent_dim) < args.latent_dim,
            f"--hybrid-split must be in {split_range}, so that both halves of z are non-empty, got {args.hybrid_split}",
        ),
        (slots and args.bottleneck != "l2", "--bottleneck topk / z-l2 are flat-model ablations; use --arch flat"),
        (slots and objects == 0, f"--copy-action False: the actions of {args.env} name no object; pass --copy-action True"),
        (
            slots and objects and args.num_slots not in (None, objects),
            f"--copy-action False gives slot k the actions of object k, so it needs one slot per object ({objects} in "
            f"{args.env}), got --num-slots {args.num_slots}; pass --copy-action True",
        ),
        (
            args.resume and (args.run_dir is None or not os.path.isfile(Path(args.run_dir, "checkpoint.pt"))),
            f"--resume needs --run-dir holding a checkpoint.pt (none in {args.run_dir})",
        ),
        (
            not (args.resume or args.eval_only) and args.run_dir and os.path.isfile(Path(args.run_dir, "checkpoint.pt")),
            f"--run-dir {args.run_dir} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir",
        ),
        (args.eval_only and args.checkpoint is None, "--eval-only needs --checkpoint: a model.pt or a checkpoint.pt"),
        (args.checkpoint and not args.eval_only, "--checkpoint is read only with --eval-only; to continue a run: --resume"),
        (args.eval_only and args.resume, "--eval-only and --resume exclude each other"),
        (run_why, f"--run-dir {args.run_dir}: {run_why}"),
        (no_wandb, "--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"),
    ]
    if problems := [message for bad, message in checks if bad]:
        fail("; ".join(problems))


def parse_args(argv: list[str]) -> tuple[Args, Path, dict | None]:
    """The checked arguments with their defaults filled in, the run dir, and the checkpoint of --eval-only or --resume."""
    check_env_flag(argv)
    args, ckpt = tyro.cli(Args, args=argv), None
    check_args(args)
    if args.eval_only:  # the model's shape comes from the checkpoint, not the command line
        ckpt = read_checkpoint(args.checkpoint, "--checkpoint", EVAL_KEYS)
        args = Args(**{**ckpt["args"], **{k: getattr(args, k) for k in EVAL_FROM_CLI}})
    args = resolve_defaults(args)
    check_args(args)  # again, with the per-arch defaults (and a checkpoint's shape) filled in
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    if args.run_dir is None and (why := path_problem(run_dir)):  # check_args checked a --run-dir given
        fail(f"--run-dir {run_dir} (the default): {why}")
    if args.resume:  # the training state, RNGs included, of the epoch the checkpoint closed
        ckpt = read_checkpoint(run_dir / "checkpoint.pt", "--resume", STATE_KEYS)
        check_resume(ckpt["args"], args)
    return args, run_dir, ckpt


def read_checkpoint(path, flag: str, keys: tuple) -> dict:
    """torch.load a model.pt or checkpoint.pt of this script, or stop with one line naming the flag, the path and why."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError) as err:
        fail(f"{flag} {path}: cannot read it ({err.strerror})")
    except Exception as err:  # a corrupt or cut-short file: UnpicklingError, EOFError, RuntimeError, OSError, ...
        fail(f"{flag} {path}: corrupt, or not a checkpoint ({type(err).__name__})")
    ckpt = ckpt if isinstance(ckpt, dict) else {}
    if ckpt.get("script") not in (None, SCRIPT):
        fail(f"{flag} {path}: made by {ckpt['script']}, not {SCRIPT}")
    if not isinstance(ckpt.get("args"), dict) or set(ckpt["args"]) != set(asdict(Args())) or any(k not in ckpt for k in keys):
        fail(f"{flag} {path}: {OLDER}")
    return ckpt


def check_resume(saved: dict, args: Args) -> None:
    """A resume continues the same run: only RESUME_MAY_CHANGE may differ from the checkpoint's arguments."""
    fixed = {k: v for k, v in saved.items() if k not in RESUME_MAY_CHANGE}
    if changed := [f"--{k.replace('_', '-')} {v} -> {getattr(args, k)}" for k, v in fixed.items() if getattr(args, k) != v]:
        fail("--resume with arguments that differ from the checkpoint's: " + "; ".join(changed))


def load_weights(what: str, modules: dict, ckpt: dict) -> None:
    """load_state_dict each module, or one line (``what``: flag and path) where its weights do not fit or are not finite."""
    for name, module in modules.items():
        try:
            module.load_state_dict(ckpt[name])
        except (RuntimeError, ValueError, KeyError, TypeError) as err:
            fail(f"{what}: its {name} does not fit the model its args describe ({str(err).splitlines()[0]})")
    if bad := first_nonfinite({k: m for k, m in modules.items() if k != "optimizer"}):
        fail(f"{what}: non-finite weights in its {bad}")


def training_state(args: Args, encoder, transition, data: datasets.Episodes, optimizer=None, counters=(), **extra) -> dict:
    """What model.pt holds (the model, its args and data shape, ``extra``); with the optimizer, what checkpoint.pt holds:
    also Adam's state, every RNG and the loop's COUNTERS."""
    state = {"args": asdict(args), "encoder": encoder.state_dict(), "transition": transition.state_dict(), **extra}
    state.update(obs_shape=list(data.obs_shape), num_actions=data.num_actions, **dict(zip(COUNTERS, counters)))
    return state if optimizer is None else {**state, "optimizer": optimizer.state_dict(), "rng": rng_state()}


def restore(ckpt: dict | None, args: Args, encoder, transition, optimizer=None, data: datasets.Episodes | None = None):
    """--resume: load the training state into the model, Adam and the RNGs and return its COUNTERS. --eval-only: load
    the checkpoint's model (with --keep best, the model kept so far) and return (global_step, the kept epoch)."""
    if ckpt is None:  # a fresh run
        return 1, 0, 0, 0, None, 0.0
    modules = {"encoder": encoder, "transition": transition}
    if args.eval_only:
        what, shape = f"--checkpoint {args.checkpoint}", (tuple(ckpt["obs_shape"]), ckpt["num_actions"])
        if shape != (data.obs_shape, data.num_actions):
            fail(
                f"{what}: trained on obs {list(shape[0])} with {shape[1]} actions; this data has obs {list(data.obs_shape)} "
                f"and {data.num_actions}"
            )
        load_weights(what, modules, ckpt.get("best") or ckpt)
        return ckpt.get("global_step", 0), ckpt["best"]["epoch"] if ckpt.get("best") else ckpt.get("kept_epoch")
    path = Path(args.run_dir, "checkpoint.pt")
    load_weights(f"--resume {path}", {**modules, "optimizer": optimizer}, ckpt)
    set_rng_state(ckpt["rng"])
    print(f"resumed from {path} at global_step={ckpt['global_step']}")
    return ckpt["epoch"] + 1, *(ckpt[k] for k in COUNTERS[1:])


def first_nonfinite(modules: dict) -> str | None:
    """the name of the first parameter with a NaN or an inf (e.g. "model.encoder.0.weight"), or None"""
    return next((f"{m}.{n}" for m, mod in modules.items() for n, p in mod.named_parameters() if not p.isfinite().all()), None)


def stop_nonfinite(what: str, update: int, global_step: int, run_dir: Path):
    kept = "checkpoint.pt holds the last good state" if (run_dir / "checkpoint.pt").is_file() else "no checkpoint was written"
    fail(f"non-finite {what} at update {update} (global_step={global_step}); {kept}")


def atomic_write(path: Path, write) -> None:
    """write(tmp), then rename it to path: a kill mid-write leaves the previous file, an interrupted write no tmp file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:  # torch.save reports a failed write (a full disk) as a RuntimeError
        fail(f"--run-dir {path.parent}: cannot write {path.name} ({getattr(err, 'strerror', None) or err})")
    finally:
        tmp.unlink(missing_ok=True)


def save_checkpoint(path: Path, state: dict) -> None:
    atomic_write(path, lambda tmp: torch.save({"script": SCRIPT, **state}, tmp))


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2)))


def make_run_dir(run_dir: Path) -> None:
    """Create --run-dir, or stop with one line where it cannot be written to, removing the folders it created."""
    created = [d for d in (run_dir, *run_dir.parents) if not os.path.exists(d)]  # deepest first; os.path: no raise
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=run_dir).close()  # can it be written to?
    except OSError as err:  # e.g. read-only, under a file, a name too long
        for d in filter(os.path.isdir, created):
            d.rmdir()
        fail(f"--run-dir {run_dir}: cannot write to it ({err.strerror or err})")


def stop_on_signals(run_dir: Path, eval_only: bool) -> None:
    """Ctrl-C (SIGINT) and SIGTERM exit with 128 + the signal (130, 143) and one line naming the checkpoint to resume."""

    def stop(signum, frame):
        ckpt, argv = run_dir / "checkpoint.pt", [a for a in sys.argv[1:] if a != "--resume"]
        if "--run-dir" not in argv and not any(a.startswith("--run-dir=") for a in argv):
            argv += ["--run-dir", str(run_dir)]
        how = "no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot be resumed"
        if eval_only:
            how = "--eval-only writes no checkpoint.pt: nothing to resume"
        elif os.path.isfile(ckpt):  # os.path: no raise on a --run-dir name too long for the file system
            how = f"resume from {ckpt} with: {shlex.join(['python', sys.argv[0], *argv, '--resume'])}"
        print(f"{SCRIPT}: interrupted by {signal.Signals(signum).name}; {how}", file=sys.stderr, flush=True)
        sys.exit(128 + signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, stop)


def rng_state() -> dict:
    """Every RNG the run draws from (python, numpy, torch, cuda), in types that torch.load(weights_only=True) accepts."""
    kind, keys, *rest = np.random.get_state()
    state = {"python": random.getstate(), "numpy": [kind, torch.from_numpy(keys.copy()), *rest]}
    cuda = {"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {}
    return {**state, "torch": torch.get_rng_state(), **cuda}


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    kind, keys, *rest = state["numpy"]
    np.random.set_state((kind, keys.numpy(), *rest))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class Progress:
    """A progress line at most every `interval` seconds (due()); report() gives the phase's time left at its measured
    rate and the run's: the phase's, then the eval episodes not yet rolled out (eval_left) at eval_rate (measured once
    the evaluation runs; until then the training's, an eval episode counted as EVAL_COST transitions)."""

    def __init__(self, interval: float, eval_left: int = 0):
        self.interval, self.last, self.eval_left, self.eval_rate = interval, time.time(), eval_left, None

    def due(self, force: bool = False) -> bool:
        if force or time.time() - self.last >= self.interval:
            self.last = time.time()
            return True
        return False

    def run_eta(self, phase_left: float | None) -> str:
        """The whole run's ETA, given the current phase's ``phase_left`` seconds (None: not measured yet)."""
        if phase_left is None or (self.eval_left and not self.eval_rate):
            return "?"
        return hms(phase_left + (self.eval_left / self.eval_rate if self.eval_left else 0.0))

    def report(self, what: str, done: float, total: float, since: float, phase: str = "them") -> None:
        left = max(total - done, 0) * (time.time() - since) / done if done > 0 else None
        print(f"{what} ETA {hms(left)} for {phase}, run ETA {self.run_eta(left)}", flush=True)


def hms(seconds: float | None) -> str:
    s = int(max(seconds, 0)) if seconds is not None and math.isfinite(seconds) else None
    return "?" if s is None else f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def machine(device: torch.device, bf16: bool) -> dict:
    """What picks the kernels, and so the last bits of every float (a seed repeats a run only where all match)."""
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo if line.startswith("flags")), [])
    info = {"cpu": cpu or "unknown", "isa": [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]}
    info |= {"cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads()}
    info |= {"torch": torch.__version__, "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}
    print("machine: " + ", ".join(f"{k} {' '.join(v) if isinstance(v, list) else v}" for k, v in info.items()))
    if bf16 and device.type == "cpu" and not {"avx512_bf16", "amx_bf16"} & set(info["isa"]):
        print("warning: this CPU has no bfloat16 matrix units (avx512_bf16, amx_bf16): --bf16 is emulated, slower than fp32")
    return info


if __name__ == "__main__":
    args, run_dir, ckpt = parse_args(sys.argv[1:])  # ckpt: the file of --eval-only or --resume
    stop_on_signals(run_dir, args.eval_only)

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    machine_info = machine(device, args.bf16)
    check_memory(args, device)  # before any data or weights exist

    # nothing is created in the run dir until the data and the model exist: a bad input leaves nothing behind
    sets, cache = "eval set" if args.eval_only else "training and eval sets", args.data_dir or datasets.default_data_dir()
    print(f"loading the {sets} of {args.env} (generated on first use, then cached in {cache}), run ETA ?", flush=True)
    eval_data = load_split(args, "eval")
    train = None if args.eval_only else load_split(args, "train")
    obs_shape, num_actions, model = eval_data.obs_shape, eval_data.num_actions, model_name(args)
    encoder, transition = build_model(args, obs_shape, num_actions, device)
    make_run_dir(run_dir)
    print(f"{model} on {args.env}: obs {obs_shape}, {num_actions} actions, device {device}, run dir {run_dir}")
    if args.track:
        import wandb

        tracking = dict(sync_tensorboard=True, config=vars(args), name=run_dir.name, save_code=True)
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, **tracking)
    # a resumed run drops the killed run's events after the checkpoint, not those logged at its step (epoch's end)
    writer = SummaryWriter(str(run_dir), purge_step=ckpt["global_step"] + 1 if args.resume else None)
    atexit.register(writer.close)  # the logs so far reach the disk also when the run stops with an error line
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    progress = Progress(args.progress_interval, (1 + len(args.eval_objects) + len(args.eval_noise)) * eval_data.num_episodes)
    epochs, start_time, wall_before = args.epochs or DATA_DEFAULTS[args.env][3], time.time(), 0.0

    if args.eval_only:  # a model.pt, or a checkpoint.pt: its model, or with --keep best the model kept so far
        global_step, kept_epoch = restore(ckpt, args, encoder, transition, data=eval_data)
    else:
        optimizer = make_optimizer(encoder, transition, args)
        start_epoch, global_step, step, skipped, best, wall_before = restore(ckpt, args, encoder, transition, optimizer)
        step_base = global_step
        energy_scale = 2.0 / args.num_slots if args.arch == "slots" else 1.0  # c-swm: 0.5 / sigma^2, mean over slots
        frames = torch.from_numpy(train.frames).to(device)  # uint8, on the device once
        actions = torch.from_numpy(train.actions).to(device)
        (E, T), stack = train.actions.shape, train.stack
        n, batches, means, done = E * T, math.ceil(E * T / args.batch_size), {}, 0
        print(f"training on {n} transitions ({E} episodes x {T}) for {epochs} epochs, batch {args.batch_size}")
        for epoch in range(start_epoch, epochs + 1):
            order, sums, count = torch.randperm(n, device=device), None, 0
            epoch_sum, epoch_batches = torch.zeros((), device=device), 0
            for i in range(0, n, args.batch_size):
                idx = order[i : i + args.batch_size]
                e, t = idx // T, idx % T
                obs, next_obs = stack_obs(frames, e, t, stack), stack_obs(frames, e, t + 1, stack)
                neg_idx = torch.randperm(len(idx), device=device)
                terms, z, h = step_losses(encoder, transition, obs, next_obs, actions[e, t], neg_idx, args, energy_scale)
                loss = sum(terms.values())
                done, last = done + 1, i + args.batch_size >= n
                if args.skip_nonfinite and not torch.isfinite(loss):  # a host sync per step
                    skipped += 1
                    writer.add_scalar("charts/skipped_batches", skipped, global_step)  # rare: logged when it happens
                    continue
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                global_step, step = global_step + len(idx), step + 1
                epoch_sum, epoch_batches = epoch_sum + loss.detach(), epoch_batches + 1  # the loss before the update

                terms = {**terms, "total": loss, "z_norm": z.detach().flatten(1).norm(dim=-1).mean()}
                if h is not None:  # PLSM: a query exists
                    terms["h_norm"] = h.detach().flatten(1).norm(dim=-1).mean()  # PLSM: how much the query still carries
                sums, count = {k: v.detach() + (sums[k] if sums else 0) for k, v in terms.items()}, count + 1
                if step % args.log_freq == 0 or last:
                    means, sums, count = {k: (v / count).item() for k, v in sums.items()}, None, 0  # one host sync
                    if bad := next((k for k, v in means.items() if not math.isfinite(v)), None):
                        stop_nonfinite(f"loss term {bad}", step, global_step, run_dir)
                    for k, v in means.items():
                        writer.add_scalar(f"stats/{k}" if k.endswith("_norm") else f"losses/{k}", v, global_step)
                    writer.add_scalar("charts/SPS", int((global_step - step_base) / (time.time() - start_time)), global_step)
                if progress.due(force=last):  # every epoch's end, and between log steps too (a cnn batch takes seconds)
                    rate = (global_step - step_base) / (time.time() - start_time)
                    progress.eval_rate = rate / EVAL_COST  # the evaluation's rate, until it is measured
                    what = f"epoch {epoch}/{epochs} global_step={global_step} SPS={int(rate)}"
                    what += "".join(f" {k}={v:.4f}" for k, v in means.items())  # the last logged interval's means
                    progress.report(what, done, batches * (epochs - start_epoch + 1), start_time, "training")
            if args.skip_nonfinite and not epoch_batches:
                fail(f"--skip-nonfinite skipped every batch of epoch {epoch} ({skipped} skipped in all): the run cannot train")
            if bad := first_nonfinite({"encoder": encoder, "transition": transition}):
                stop_nonfinite(f"parameter {bad}", step, global_step, run_dir)
            epoch_loss = (epoch_sum / epoch_batches).item() if epoch_batches else math.nan  # one host sync per epoch
            writer.add_scalar("charts/epoch_loss", epoch_loss, global_step)
            if args.keep == "best":
                best = keep_best(best, epoch, epoch_loss, encoder, transition)
            if args.checkpoint_freq and epoch % args.checkpoint_freq == 0 and epoch < epochs:
                counters = (epoch, global_step, step, skipped, best, wall_before + time.time() - start_time)
                save_checkpoint(
                    run_dir / "checkpoint.pt", training_state(args, encoder, transition, eval_data, optimizer, counters)
                )
                writer.flush()  # the logs up to the checkpoint reach the disk: a resumed run's logs then miss nothing
        if best is not None:  # evaluate and save the kept model, as c-swm's eval.py loads its model.pt
            encoder.load_state_dict(best["encoder"])
            transition.load_state_dict(best["transition"])
            print(f"kept the model after epoch {best['epoch']} (mean training loss {best['loss']:.6f})")
        kept_epoch = best["epoch"] if best else None
        if args.save_model:
            state = training_state(args, encoder, transition, eval_data, global_step=global_step, kept_epoch=kept_epoch)
            save_checkpoint(run_dir / "model.pt", state)
            print(f"model saved to {run_dir / 'model.pt'}")
    train_time = time.time() - start_time

    evals = {
        name: evaluate(encoder, transition, data, args.horizons, device, args.eval_chunk, progress, name)
        for name, data in eval_sets(args, eval_data, progress)
    }
    for h, res in evals["eval"].items():
        writer.add_scalar(f"eval/hits_at_1_h{h}", res["hits_at_1"], global_step)
        writer.add_scalar(f"eval/mrr_h{h}", res["mrr"], global_step)
    print(f"\n{'evaluation':<20} {'horizon':>7} {'Hits@1':>8} {'MRR':>8}")
    for name, res in evals.items():
        for h in sorted(res, key=int):
            print(f"{name:<20} {h:>7} {100 * res[h]['hits_at_1']:>7.2f}% {100 * res[h]['mrr']:>7.2f}%")
    summary = {"script": SCRIPT, "env": args.env, "seed": args.seed, "plsm": args.plsm, "beta": args.beta, "model": model}
    summary.update(global_step=global_step, wall_time_s=wall_before + time.time() - start_time)
    summary.update(sps=0.0 if args.eval_only else (global_step - step_base) / train_time, kept_epoch=kept_epoch)
    write_json(run_dir / "summary.json", {**summary, "args": asdict(args), "machine": machine_info, **evals})
    plot_hits(run_dir / "hits_at_1.png", evals)
    print(f"wrote {run_dir / 'summary.json'} and {run_dir / 'hits_at_1.png'}")
    writer.close()
    if args.track:
        wandb.finish()
