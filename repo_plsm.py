# docs and experiment results can be found at docs/repo_plsm.md
"""RePo (Zhu et al. 2023) with a PLSM-updated GRU (Saanum, Dayan & Schulz 2024, Sec. 3.2 and App. J.5), on
DeepMind Control from 64x64 pixels with distracting grayscale video backgrounds.

RePo:  b' = GRU(elu(W [s, a]), b)                      model loss = reward NLL + lambda (KL - 3)   (--no-plsm)
PLSM:  h = f(s, a),  b' = GRU(elu(W [h, a]), b)        model loss = reward NLL + lambda (KL - 3) + beta ||h||^2
b is the deterministic belief (200), s the Gaussian stochastic state (30), lambda a Lagrange multiplier trained by
dual gradient steps so that the balanced KL stays at 3 nats. The actor and value learn in imagination (horizon 15,
lambda-returns, dynamics backprop), as in zchuning/repo's Dreamer base.
"""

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
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.distributions import Normal, kl_divergence
from torch.utils.tensorboard import SummaryWriter

import datasets

# Headless rendering through Mesa (llvmpipe) unless the user chose a backend; dm_control is imported after this.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("GALLIUM_DRIVER", "llvmpipe")


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch, the DMC tasks and the background sampling)"""
    torch_deterministic: bool = True
    """if toggled, sets `torch.backends.cudnn.deterministic=True` (and turns cuDNN's autotuner off)"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (pip install wandb)"""
    wandb_project_name: str = "plsm"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """write the first episode of every evaluation, composited frames included, to {run_dir}/videos/"""
    run_dir: str | None = None
    """where outputs go; default runs/{env}__{exp_name}__{seed}__{unix_time}"""
    save_model: bool = False
    """save {run_dir}/model.pt at the end (and evaluate from it)"""
    eval_only: bool = False
    """only evaluate the model in --checkpoint (no training)"""
    checkpoint: str | None = None
    """a model.pt (--save-model) or checkpoint.pt (--checkpoint-freq) of this script to evaluate with --eval-only"""
    checkpoint_freq: int = 1000
    """write the whole training state to {run_dir}/checkpoint.pt every N env steps, at the next episode end (0: never)"""
    checkpoint_buffer: bool = False
    """also keep the replay buffer in checkpoint.pt, so that a resumed run matches an unbroken one exactly"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt"""
    skip_nonfinite: bool = False
    """skip a gradient step whose loss is not finite (counted in charts/skipped_batches) instead of stopping"""
    bf16: bool = False
    """autocast the matmuls and convolutions to bfloat16; weights, Adam, losses, KL and returns stay fp32"""
    progress_interval: float = 10.0
    """seconds between progress lines on the terminal (acting, training phases, evaluation); 0 prints them all"""

    # Environment arguments
    env: str = "walker-run"
    """the DMC task, DOMAIN-TASK (cup-catch is an alias of ball_in_cup-catch, finger-turn-hard of finger-turn_hard).
    The tasks: acrobot: swingup, swingup_sparse; ball_in_cup: catch; cartpole: balance, balance_sparse, swingup,
    swingup_sparse, two_poles, three_poles; cheetah: run; dog: stand, walk, trot, run, fetch; finger: spin, turn_easy,
    turn_hard; fish: upright, swim; hopper: stand, hop; humanoid: stand, walk, run, run_pure_state; humanoid_CMU:
    stand, walk, run; manipulator: bring_ball, bring_peg, insert_ball, insert_peg; pendulum: swingup; point_mass:
    easy, hard; quadruped: walk, run, escape, fetch; reacher: easy, hard; stacker: stack_2, stack_4; swimmer:
    swimmer6, swimmer15; walker: stand, walk, run (lqr's are refused: unbounded actions)"""
    action_repeat: int = 2
    """env steps per agent decision (PLSM App. J.5: 2 on every task)"""
    episode_length: int = 1000
    """env steps per episode (at most DMC's time limit, 1000)"""
    background: Literal["procedural", "davis", "folder", "none"] = "procedural"
    """distracting background videos: procedural (datasets.py's), davis (the paper's DAVIS 2017), folder, none"""
    background_dir: str | None = None
    """--background davis: a DAVIS 2017 JPEGImages/480p folder; --background folder: a folder of videos"""
    background_key: Literal["reference", "all-planes"] = "reference"
    """which pixels show the video: reference (RePo's colour key: the sky, and floors but grey ones), all-planes"""
    eval_backgrounds: Literal["train", "held-out"] = "train"
    """videos of the evaluation episodes: train (the reference's) or held-out (videos never trained on)"""
    num_videos: int = 20
    """--background procedural: videos generated (a quarter of them held out, for --eval-backgrounds held-out)"""
    video_frames: int = 500
    """frames per background video (procedural length; the cap for davis and folder videos)"""
    data_dir: str | None = None
    """cache folder of the procedural videos; default $PLSM_DATA_DIR, else ~/.cache/plsm"""

    # Algorithm specific arguments
    total_timesteps: int = 1_000_000
    """total env steps, prefill included"""
    learning_starts: int = 10_000
    """env steps of uniform random actions before the first update (RePo's prefill: 5000 x action repeat)"""
    buffer_size: int = 500_000
    """replay capacity in agent steps (transitions)"""
    train_every: int = 1000
    """env steps between training phases (RePo: every 500 agent steps x action repeat)"""
    train_steps: int = 100
    """gradient steps per training phase"""
    batch_size: int = 50
    """sequences per batch"""
    chunk_length: int = 50
    """steps per sequence"""
    horizon: int = 15
    """imagination horizon (14 imagined states, as zchuning/repo)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """lambda of the lambda-returns"""
    model_lr: float = 3e-4
    """world-model learning rate (encoder, RSSM, reward head, probe decoder)"""
    actor_lr: float = 8e-5
    """actor learning rate"""
    value_lr: float = 8e-5
    """value learning rate"""
    grad_clip: float = 100.0
    """gradient norm clip of each optimiser"""
    action_entropy: float = 3e-4
    """weight of the action entropy bonus in the actor loss"""
    target_kl: float = 3.0
    """the KL constraint, in nats"""
    kl_balance: float = 5 / 6
    """weight of KL(sg(post) || prior); 1 - it on KL(post || sg(prior)) (RePo: prior_train_steps 5 -> 5/6)"""
    init_lagrange: float = 1e-5
    """initial Lagrange multiplier of the KL constraint"""
    lagrange_lr: float = 1e-4
    """Adam learning rate of the log multiplier's dual steps"""
    deter_size: int = 200
    """deterministic belief (GRU) size"""
    stoch_size: int = 30
    """stochastic state size"""
    hidden_size: int = 200
    """hidden units of the RSSM, reward, value and actor MLPs"""
    probe_decoder: bool = False
    """also train RePo's probe image decoder on detached features (no gradient reaches the model; figures only)"""
    eval_freq: int = 10_000
    """env steps between evaluations (RePo: every 5000 agent steps); 0: only at the end"""
    eval_episodes: int = 15
    """episodes per evaluation (the paper: 15), with the policy's mode"""

    # PLSM specific arguments
    plsm: bool = True  # PLSM: the query network and its penalty (--no-plsm: RePo)
    """PLSM: the GRU input is built from a query h = f(s, a) with beta * ||h||^2; --no-plsm is the original RePo"""
    beta: float = 1e-7  # PLSM: the penalty's weight
    """weight of the PLSM regulariser beta * ||h||^2 (the paper: 1e-7 on every task)"""
    query_dim: int = 30  # PLSM: the query's size
    """|h|, the query network's output size"""
    query_sees_belief: bool = False  # PLSM: an option of the query's input
    """let the query also see the deterministic belief, h = f(b, s, a); default h = f(s, a)"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/repo_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294957295]",  # numpy / dm_control seeds are < 2^32, and the eval env's seed adds 10000
    "episode_length": "[1, 1000]",  # DMC ends every task's episodes at 1000 env steps (lqr aside)
    "chunk_length": "[2, inf)",  # a chunk's first step only starts the filter: losses need a second one
    "horizon": "[3, inf)",  # lambda-returns need two imagined steps
    "beta": "[0, inf)",  # PLSM: the penalty's weight
    "checkpoint_freq": "[0, inf)", "progress_interval": "[0, inf)", "action_repeat": "[1, inf)", "num_videos": "[1, inf)",
    "video_frames": "[1, inf)", "total_timesteps": "[1, inf)", "learning_starts": "[0, inf)", "buffer_size": "[1, inf)",
    "train_every": "[1, inf)", "train_steps": "[1, inf)", "batch_size": "[1, inf)", "gamma": "(0, 1]",
    "gae_lambda": "[0, 1]", "model_lr": "(0, inf)", "actor_lr": "(0, inf)", "value_lr": "(0, inf)", "grad_clip": "(0, inf)",
    "action_entropy": "[0, inf)", "target_kl": "(0, inf)", "kl_balance": "[0, 1]", "init_lagrange": "(0, inf)",
    "lagrange_lr": "(0, inf)", "deter_size": "[1, inf)", "stoch_size": "[1, inf)", "hidden_size": "[1, inf)",
    "eval_freq": "[0, inf)", "eval_episodes": "[1, inf)", "query_dim": "[1, inf)",  # PLSM: the query's size
}  # fmt: skip
# arguments a resumed run may change; any other difference is refused, since it would change the run
RESUME_MAY_CHANGE = (
    "exp_name torch_deterministic cuda track wandb_project_name wandb_entity capture_video run_dir save_model eval_only "
    "checkpoint checkpoint_freq resume skip_nonfinite bf16 progress_interval data_dir total_timesteps"
).split()
# what --eval-only reads from the command line: all but the networks' shape, which comes from the checkpoint
SHAPE = "env action_repeat deter_size stoch_size hidden_size probe_decoder plsm query_dim query_sees_belief".split()
EVAL_FROM_CLI = [k for k in Args.__dataclass_fields__ if k not in SHAPE]
MODEL_KEYS = ("args", "world_model", "actor", "value", "global_step")  # what --eval-only needs, in both files
STATE_KEYS = (*MODEL_KEYS, "optimizers", "log_lagrange", "rng", "loop")
OBS_BYTES = 3 * 64 * 64  # one uint8 observation in the replay buffer


# TRY NOT TO MODIFY: the environment
GREY_FLOOR_DOMAINS = ("walker", "hopper", "cheetah", "stacker")  # RePo's suite includes materials_white_floor.xml here
SUPERSAMPLE = 4  # the segmentation render's resolution, per side, over the observation's


def parse_env(name: str) -> tuple[str, str]:
    """DOMAIN-TASK split at the first '-', cup an alias of ball_in_cup; finger-turn-hard matches finger-turn_hard."""
    from dm_control import suite

    domain, _, task = name.partition("-")
    domain = {"cup": "ball_in_cup"}.get(domain, domain)
    if domain == "lqr":
        raise ValueError(f"--env {name}: lqr's actions are unbounded (+-1e10), the rewards overflow; pick another task")
    for candidate in (task, task.replace("-", "_")):
        if (domain, candidate) in suite.ALL_TASKS:
            return domain, candidate
    names = {f"{d}-{t}".lower(): f"{d}-{t}" for d, t in suite.ALL_TASKS} | {"cup-catch": "cup-catch"}
    close = [names[n] for n in difflib.get_close_matches(name.lower(), names, n=3, cutoff=0.6)]
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    raise ValueError(f"--env {name} is not a DMC task{hint} (every choice: python {SCRIPT} --help, docs/repo_plsm.md#usage)")


def background_geoms(model, domain: str, key: str) -> np.ndarray:
    """One bool per geom, True for the geoms the video replaces (--background-key; docs/repo_plsm.md, Backgrounds),
    and a last True entry, which the skybox's id -1 indexes."""
    import mujoco

    if key == "all-planes":
        return np.append(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE, True)
    blue = {"background"} if domain in GREY_FLOOR_DOMAINS else {"grid", "background"}
    blue_material = np.array([m >= 0 and model.id2name(m, "material") in blue for m in model.geom_matid], bool)
    return np.append(blue_material | (model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD), True)


def grey_floor(physics) -> None:
    """Give the grid texture the grey of RePo's materials_white_floor.xml (checker .1 / .2, edges .2): the stock
    texture's red channel holds exactly those values (.1 .2 .3 / .2 .3 .4), so it is copied into green and blue."""
    m = physics.model
    tex = m.mat_texid[m.name2id("grid", "material")].max()  # its one texture role in use
    n = m.tex_nchannel[tex]
    texels = m.tex_data[m.tex_adr[tex] : m.tex_adr[tex] + m.tex_width[tex] * m.tex_height[tex] * n].reshape(-1, n)
    texels[:, 1:3] = texels[:, :1]  # a view: this writes the model's texture, before any GL context uploads it


def background_mask(seg: np.ndarray, is_background: np.ndarray, factor: int = SUPERSAMPLE) -> np.ndarray:
    """Background pixels from a segmentation render ``factor`` times the frame's size: only those whose factor^2
    samples all show the skybox (id -1) or a background geom, so geoms thinner than a pixel are kept."""
    ids, types = seg[..., 0], seg[..., 1]
    bg = is_background[ids] & ((types == 5) | (ids == -1))  # 5 = mjOBJ_GEOM
    h, w = bg.shape[0] // factor, bg.shape[1] // factor
    return bg.reshape(h, factor, w, factor).all((1, 3))


def background_sets(args: Args) -> tuple[list, list]:
    """(training videos, evaluation videos): the evaluation episodes show the training videos (the reference's
    choice) or, with --eval-backgrounds held-out, the videos datasets.py holds out."""
    size, n, frames = 64, args.num_videos, args.video_frames
    train, held_out = datasets.background_videos(args.background, args.background_dir, size, n, frames, 0, args.data_dir)
    if args.eval_backgrounds == "held-out" and held_out is train:  # datasets.py's split of a single video
        raise ValueError(f"--eval-backgrounds held-out needs at least 2 videos, one held out: {args.background_dir} has 1")
    return train, (train if args.eval_backgrounds == "train" else held_out)


class DistractingDMC:
    """A DMC task from uint8 (3, 64, 64) pixels (camera 2 for quadruped, else 0; actions in [-1, 1]), with action
    repeat, a step limit and a grayscale video background: a random video and start frame per episode, one frame per
    env step, rendered once per agent step, after the last repeat."""

    def __init__(self, name: str, seed: int, videos: list, action_repeat: int, episode_length: int, key="reference"):
        from dm_control import suite

        domain, task = parse_env(name)
        self.env = suite.load(domain, task, task_kwargs={"random": seed})
        self.camera = 2 if domain == "quadruped" else 0
        spec = self.env.action_spec()
        self.low, self.high, self.action_dim = spec.minimum, spec.maximum, spec.shape[0]
        self.videos, self.repeat, self.limit, self.size = videos, action_repeat, episode_length, 64
        self.bg_rng = np.random.default_rng(seed)
        if key == "reference" and domain in GREY_FLOOR_DOMAINS:
            grey_floor(self.env.physics)
        self.is_background = background_geoms(self.env.physics.model, domain, key)
        self.video, self.frame, self.t = None, 0, 0

    def mask(self) -> np.ndarray:
        """(H, W) bool: the pixels the video replaces in the current state."""
        n = self.size * SUPERSAMPLE
        return background_mask(self.env.physics.render(n, n, camera_id=self.camera, segmentation=True), self.is_background)

    def render(self, plain: bool = False) -> np.ndarray:
        rgb = self.env.physics.render(self.size, self.size, camera_id=self.camera)
        if not plain and self.videos:  # the grayscale video frame pasted into the background pixels
            mask = self.mask()
            rgb[mask] = self.video[self.frame % len(self.video)][mask][:, None]
        return rgb

    def reset(self) -> np.ndarray:
        if self.videos:  # PLSM App. J.5: a background video sampled at random per episode
            self.video = self.videos[self.bg_rng.integers(len(self.videos))]
            self.frame = int(self.bg_rng.integers(len(self.video)))
        self.env.reset()
        self.t = 0
        return np.ascontiguousarray(self.render().transpose(2, 0, 1))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, int]:
        """One agent step: (obs, summed reward, episode over, env steps taken)."""
        if not np.isfinite(action).all():  # MuJoCo would raise a PhysicsError (mjWARN_BADCTRL)
            fail(f"the policy's action is not finite ({action}) at env step {self.t} of an episode: the model diverged")
        action = self.low + (np.clip(action, -1, 1) + 1) * 0.5 * (self.high - self.low)
        reward, start = 0.0, self.t
        for _ in range(self.repeat):
            ts = self.env.step(action)
            reward += ts.reward or 0.0
            self.t += 1
            if ts.last() or self.t >= self.limit:
                break
        self.frame += self.t - start  # one video frame per env step, as RePo's DMCEnv and the Distracting Control Suite
        obs = np.ascontiguousarray(self.render().transpose(2, 0, 1))
        return obs, reward, ts.last() or self.t >= self.limit, self.t - start

    def rng_state(self) -> dict:
        """The task's RandomState (initial states) and the background sampler, to restore at an episode boundary."""
        return {"task": np_to_saved(self.env.task.random.get_state()), "bg": self.bg_rng.bit_generator.state}

    def set_rng_state(self, state: dict) -> None:
        self.env.task.random.set_state(saved_to_np(state["task"]))
        self.bg_rng.bit_generator.state = state["bg"]


def make_envs(args: Args) -> tuple[DistractingDMC, DistractingDMC, int, int]:
    """(training env, evaluation env, train videos, eval videos), or one line naming the flag and path that failed:
    datasets.py's errors (a --background-dir without readable videos, an unwritable video cache) included."""
    try:
        train_videos, eval_videos = background_sets(args)
        kw = dict(action_repeat=args.action_repeat, episode_length=args.episode_length, key=args.background_key)
        env = DistractingDMC(args.env, args.seed, train_videos, **kw)
        eval_env = DistractingDMC(args.env, args.seed + 10_000, eval_videos, **kw)
    except OSError as err:  # FileNotFoundError from datasets.py's checks, PermissionError, a read-only file system
        if args.background in ("davis", "folder"):  # read in place, never cached
            flag, path = "--background-dir", args.background_dir
        else:  # the procedural videos' cache
            flag, path = "--data-dir", args.data_dir or datasets.default_data_dir()
        where = f" ({err.filename})" if err.filename and str(err.filename) != str(path) else ""
        fail(f"{flag} {path}: {err.strerror or err}{where}")
    except ValueError as err:  # held-out with one video, an --env that check_args has not seen (--eval-only)
        fail(str(err))
    return env, eval_env, len(train_videos), len(eval_videos)


class SequenceBuffer:
    """RePo's SequenceReplayBuffer: rows (o_t, a_t, r_t, done_t); chunks may cross episode ends (done masks them)."""

    FIELDS = ("obs", "actions", "rewards", "dones")

    def __init__(self, capacity: int, obs_shape: tuple, action_dim: int):
        self.obs = np.zeros((capacity, *obs_shape), np.uint8)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.capacity, self.pos, self.full = capacity, 0, False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs, action, reward, done):
        self.obs[self.pos], self.actions[self.pos], self.rewards[self.pos], self.dones[self.pos] = obs, action, reward, done
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def sample(self, batch_size: int, length: int) -> tuple:
        """(obs, actions, rewards, dones), time-major (length, batch, ...); never across the write position."""
        starts = np.random.randint(0, len(self) - length, size=batch_size)
        idx = (starts[None] + np.arange(length)[:, None]) + (self.pos if self.full else 0)
        idx %= len(self)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.dones[idx]

    def state_dict(self) -> dict:
        n = len(self)  # views, not copies: torch.save writes only the filled rows, and no copy of the pixels is made
        return {**{k: torch.from_numpy(getattr(self, k)[:n]) for k in self.FIELDS}, "pos": self.pos, "full": self.full}

    def load_state_dict(self, state: dict) -> None:
        for k in self.FIELDS:
            getattr(self, k)[: len(state[k])] = state[k].numpy()
        self.pos, self.full = state["pos"], state["full"]


# ALGO LOGIC: initialize agent here:
class Sequential(nn.Sequential):
    """nn.Sequential whose output comes back in its input's dtype (a no-op without --bf16), so under autocast only the
    layers inside run in bfloat16 and every loss, KL and return downstream is fp32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x).to(x.dtype)


def mlp(inp: int, hidden: int, layers: int, out: int) -> Sequential:
    """``layers`` hidden Linear-ELU layers of ``hidden`` units, then a linear output (RePo's dense heads)."""
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ELU()]
        d = hidden
    return Sequential(*mods, nn.Linear(d, out))


class Encoder(nn.Module):
    """Dreamer's 4-conv encoder: 4x4 kernels, stride 2, 32/64/128/256 channels, ReLU; 3x64x64 -> 1024."""

    def __init__(self):
        super().__init__()
        chans = (3, 32, 64, 128, 256)
        self.convs = Sequential(*[m for i, o in zip(chans, chans[1:]) for m in (nn.Conv2d(i, o, 4, stride=2), nn.ReLU())])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # channels_last: faster on a CPU in fp32 and bf16 alike (docs/repo_plsm.md, Speed); the values are the same
        return self.convs(obs.contiguous(memory_format=torch.channels_last)).flatten(1)


class Decoder(nn.Module):
    """Dreamer's deconv decoder, used by RePo only as a probe on detached features (--probe-decoder)."""

    def __init__(self, feat_dim: int):
        super().__init__()
        self.fc = nn.Linear(feat_dim, 1024)
        layers = [(1024, 128, 5), (128, 64, 5), (64, 32, 6), (32, 3, 6)]
        self.deconvs = nn.Sequential(
            *[m for i, o, k in layers for m in (nn.ConvTranspose2d(i, o, k, stride=2), nn.ReLU())][:-1]
        )

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.deconvs(self.fc(feat)[:, :, None, None]).to(feat.dtype)


class RSSM(nn.Module):
    """RePo's Gaussian TransitionModel (rssm.py): GRU belief, prior p(s|b), posterior q(s|b, embed), min std 0.1; the
    PLSM query is h = f(s, a), or f(b, s, a) with --query-sees-belief (the equations: this file's docstring)."""

    def __init__(self, action_dim, deter, stoch, hidden, embed, plsm: bool, query_dim: int, query_sees_belief: bool):
        super().__init__()
        self.stoch, self.query = stoch, None  # PLSM: None: RePo's GRU input
        self.query_sees_belief = query_sees_belief  # PLSM: what the query sees
        if plsm:  # PLSM: the query network, and the GRU input built from it
            query_in = stoch + action_dim + (deter if query_sees_belief else 0)  # PLSM: the query's input
            self.query = mlp(query_in, hidden, 1, query_dim)  # PLSM: query network h = f(s, a)
            self.fc_input = nn.Linear(query_dim + action_dim, deter)  # PLSM: the GRU input is built from (h, a)
        else:
            self.fc_input = nn.Linear(stoch + action_dim, deter)
        self.gru = nn.GRUCell(deter, deter)
        self.fc_prior, self.fc_posterior = mlp(deter, hidden, 1, 2 * stoch), mlp(deter + embed, hidden, 1, 2 * stoch)

    def belief_step(self, belief, state, action) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The deterministic update (RePo's compute_belief); returns the new belief and the query h (None in RePo)."""
        if self.query is None:  # PLSM: RePo's input, W [s, a]
            return self.gru(F.elu(self.fc_input(torch.cat([state, action], -1))), belief).to(belief.dtype), None
        query_in = [belief, state, action] if self.query_sees_belief else [state, action]  # PLSM: what f sees
        h = self.query(torch.cat(query_in, -1))  # PLSM: h = f(s, a)
        b = self.gru(F.elu(self.fc_input(torch.cat([h, action], -1))), belief).to(belief.dtype)  # PLSM: GRU(elu(W [h, a]), b)
        return b, h  # PLSM: the query too, for its penalty

    @staticmethod
    def gaussian(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std = out.chunk(2, -1)
        return mean, F.softplus(std) + 0.1

    def observe(self, embeds, actions, nonterms, belief, state) -> dict:
        """Filter a sequence: b_{t+1} from (b_t, s_t masked by nonterm_t, a_t), s_{t+1} ~ q(. | b_{t+1}, e_{t+1}).
        Inputs are time-major (T, B, .): embeds of o_1..o_T, actions and nonterms of steps 0..T-1."""
        out = {k: [] for k in ("belief", "state", "prior_mean", "prior_std", "post_mean", "post_std", "h")}  # PLSM: h
        for t in range(actions.shape[0]):
            belief, h = self.belief_step(belief, state * nonterms[t], actions[t])  # PLSM: h, the query
            prior_mean, prior_std = self.gaussian(self.fc_prior(belief))
            post_mean, post_std = self.gaussian(self.fc_posterior(torch.cat([belief, embeds[t]], -1)))
            state = post_mean + post_std * torch.randn_like(post_mean)
            for k, v in zip(out, (belief, state, prior_mean, prior_std, post_mean, post_std, h)):
                out[k].append(v)
        return {k: torch.stack(v) if v[0] is not None else None for k, v in out.items()}  # PLSM: h is None in RePo

    def imagine(self, belief, state, actor: "Actor", horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """horizon - 1 prior steps under the actor (RePo's imagine); the policy sees detached inputs."""
        beliefs, states = [], []
        for _ in range(horizon - 1):
            action = actor.sample(torch.cat([belief, state], -1).detach())
            belief, _ = self.belief_step(belief, state, action)  # PLSM: imagination takes the same (query) path
            mean, std = self.gaussian(self.fc_prior(belief))
            state = mean + std * torch.randn_like(mean)
            beliefs.append(belief)
            states.append(state)
        return torch.stack(beliefs), torch.stack(states)


class WorldModel(nn.Module):
    """Everything the model optimiser trains: encoder, RSSM, reward head, and the optional probe decoder."""

    def __init__(self, args: Args, action_dim: int):
        super().__init__()
        feat, a = args.deter_size + args.stoch_size, args
        self.encoder = Encoder()
        sizes = (a.deter_size, a.stoch_size, a.hidden_size, 1024)
        self.rssm = RSSM(action_dim, *sizes, a.plsm, a.query_dim, a.query_sees_belief)  # PLSM: the query's settings
        self.reward = mlp(feat, args.hidden_size, 3, 1)
        self.decoder = Decoder(feat) if args.probe_decoder else None


class Actor(nn.Module):
    """RePo's tanh-Normal actor: 4 x hidden ELU, mean 5 tanh(mu / 5), std softplus(.) + 0.1."""

    def __init__(self, feat_dim: int, hidden: int, action_dim: int):
        super().__init__()
        self.net = mlp(feat_dim, hidden, 4, 2 * action_dim)

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std = self.net(feat).chunk(2, -1)
        return 5 * torch.tanh(mean / 5), F.softplus(std) + 0.1

    def sample(self, feat: torch.Tensor) -> torch.Tensor:
        mean, std = self(feat)
        return torch.tanh(mean + std * torch.randn_like(mean))

    def mode(self, feat: torch.Tensor, samples: int = 100) -> torch.Tensor:
        """RePo's SampleDist.mode: the most likely of 100 samples (used for evaluation)."""
        mean, std = self(feat)
        x = mean + std * torch.randn(samples, *mean.shape, device=mean.device)
        best = tanh_normal_log_prob(x, mean, std).argmax(0)  # (B,)
        return torch.tanh(x.gather(0, best[None, :, None].expand(1, *mean.shape))[0])


def normal(mean: torch.Tensor, std) -> Normal:
    """A Normal that takes non-finite parameters (torch's check would raise a ValueError at once): a divergence then
    reaches the training phase's finiteness check and its one line, whichever op met the NaN first."""
    return Normal(mean, std, validate_args=False)


def tanh_normal_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log pi(tanh(x)) of the pre-tanh sample x, with RePo's TanhBijector log-det 2 (log 2 - x - softplus(-2x))."""
    return (normal(mean, std).log_prob(x) - 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))).sum(-1)


def tanh_normal_entropy(mean: torch.Tensor, std: torch.Tensor, samples: int = 100) -> torch.Tensor:
    """RePo's SampleDist.entropy, -mean log pi(a) over 100 samples, averaged over states. With x = mean + std eps,
    log N(x; mean, std) = -eps^2 / 2 - log std - log(2 pi) / 2 exactly, so only the tanh log-det needs the samples."""
    eps = torch.randn(samples, *mean.shape, device=mean.device)
    x = mean + std * eps
    log_det = 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))
    gauss = (0.5 * eps.pow(2)).mean(0) + std.log() + 0.5 * math.log(2 * math.pi)
    return (gauss + log_det.mean(0)).sum(-1).mean()


def preprocess(obs: torch.Tensor) -> torch.Tensor:
    """uint8 pixels to [-1, 1]."""
    return obs.float() / 127.5 - 1.0


def lambda_return(reward, value, discount, bootstrap, lam: float) -> torch.Tensor:
    """Dreamer's lambda-return (time-major): R_t = r_t + d_t ((1 - lam) v_{t+1} + lam R_{t+1}), R_T = bootstrap."""
    next_values = torch.cat([value[1:], bootstrap[None]], 0)
    inputs = reward + discount * next_values * (1 - lam)
    last, returns = bootstrap, []
    for t in reversed(range(len(inputs))):
        last = inputs[t] + discount[t] * lam * last
        returns.append(last)
    return torch.stack(returns[::-1])


def balanced_kl(post_mean, post_std, prior_mean, prior_std, alpha: float) -> torch.Tensor:
    """alpha KL(sg(post) || prior) + (1 - alpha) KL(post || sg(prior)), summed over the state, averaged over (T, B)."""
    kl_prior = kl_divergence(normal(post_mean.detach(), post_std.detach()), normal(prior_mean, prior_std)).sum(-1).mean()
    kl_post = kl_divergence(normal(post_mean, post_std), normal(prior_mean.detach(), prior_std.detach())).sum(-1).mean()
    return alpha * kl_prior + (1 - alpha) * kl_post


def optimize(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: list, grad_clip: float, inputs=None) -> None:
    """One step of an optimiser: its gradients from loss (into ``inputs`` alone, if given), their norm clipped."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=inputs)
    nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()


def dual_step(log_lagrange: torch.Tensor, optimizer: torch.optim.Optimizer, kl_violation: torch.Tensor) -> torch.Tensor:
    """RePo's dual update: descend -log(lambda) sg(KL - target), so lambda grows while KL > target, shrinks below."""
    loss = -log_lagrange * kl_violation.detach()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach()


def model_losses(wm: WorldModel, log_lagrange, obs, actions, rewards, dones, args: Args) -> tuple[dict, dict, tuple]:
    """RePo's train_dynamics: reward NLL + lambda (KL - target) [+ probe] [+ PLSM's beta ||h||^2]; no reconstruction
    gradient reaches the model. Returns (loss terms, stats, detached (beliefs, states) to start imagination from)."""
    T, B = actions.shape[:2]
    x = preprocess(obs[1:].flatten(0, 1))
    embeds = wm.encoder(x).view(T - 1, B, -1)  # o_0's embedding is never used by RePo's observe
    nonterms = (1.0 - dones)[..., None]
    zeros = actions.new_zeros
    post = wm.rssm.observe(embeds, actions[:-1], nonterms[:-1], zeros(B, args.deter_size), zeros(B, args.stoch_size))
    feat = torch.cat([post["belief"], post["state"]], -1)
    reward_pred = wm.reward(feat).squeeze(-1)
    mask = nonterms[:-1, :, 0]
    terms = {"reward_loss": (-normal(reward_pred, 1.0).log_prob(rewards[:-1]) * mask).mean()}
    kl = balanced_kl(post["post_mean"], post["post_std"], post["prior_mean"], post["prior_std"], args.kl_balance)
    terms["kl_loss"] = log_lagrange.exp().detach() * (kl - args.target_kl)
    stats = {"kl_div": kl.detach(), "z_norm": post["state"].detach().norm(dim=-1).mean()}
    if wm.decoder is not None:  # a probe: trained on detached features, its gradient stops there
        recon = wm.decoder(feat.detach().flatten(0, 1))
        terms["probe_obs_loss"] = -normal(recon, 1.0).log_prob(x).sum((1, 2, 3)).mean()
    if post["h"] is not None:  # PLSM: the penalty on the query
        terms["plsm_reg"] = args.beta * post["h"].pow(2).sum(-1).mean()  # PLSM: beta * ||h||^2
        stats["h_norm"] = post["h"].detach().norm(dim=-1).mean()  # PLSM: how much the query still carries
    return terms, stats, (post["belief"].detach().flatten(0, 1), post["state"].detach().flatten(0, 1))


def behaviour_losses(wm: WorldModel, actor: Actor, value: nn.Module, belief, state, args: Args) -> dict:
    """RePo's train_actor_critic: imagine horizon - 1 steps, lambda-returns from the reward and value heads, the
    actor by dynamics backprop with an entropy bonus (100-sample estimate), the value by regression on sg(returns)."""
    imag_belief, imag_state = wm.rssm.imagine(belief, state, actor, args.horizon)
    feat = torch.cat([imag_belief, imag_state], -1)
    reward_pred = wm.reward(feat).squeeze(-1)
    value_pred = value(feat).squeeze(-1)
    discount = args.gamma * torch.ones_like(reward_pred[:-1])
    returns = lambda_return(reward_pred[:-1], value_pred[:-1], discount, value_pred[-1], args.gae_lambda)
    entropy = tanh_normal_entropy(*actor(feat.flatten(0, 1)))
    actor_loss = -returns.mean() - args.action_entropy * entropy
    value_loss = -normal(value(feat[:-1].detach()).squeeze(-1), 1.0).log_prob(returns.detach()).mean()
    return {"actor_loss": actor_loss, "value_loss": value_loss, "action_entropy": entropy.detach()}


def autocast(args: Args, device: torch.device) -> torch.autocast:
    """--bf16: the matmuls and convolutions in bfloat16 under autocast; the networks cast their outputs back to fp32."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


@torch.no_grad()
def act(wm: WorldModel, actor: Actor, latent: tuple, obs: np.ndarray, args: Args, device, explore: bool) -> tuple:
    """Filter one observation into (belief, state) and pick an action: a policy sample, or its mode for evaluation."""
    belief, state, action = latent
    with autocast(args, device):
        embed = wm.encoder(preprocess(torch.from_numpy(obs).to(device)[None]))
        belief, _ = wm.rssm.belief_step(belief, state, action)  # PLSM: the belief through the query (h unused here)
        mean, std = wm.rssm.gaussian(wm.rssm.fc_posterior(torch.cat([belief, embed], -1)))
        state = mean + std * torch.randn_like(mean)
        feat = torch.cat([belief, state], -1)
        action = actor.sample(feat) if explore else actor.mode(feat)
    return belief, state, action


def initial_latent(args: Args, action_dim: int, device) -> tuple:
    return tuple(torch.zeros(1, n, device=device) for n in (args.deter_size, args.stoch_size, action_dim))


def evaluate(env: DistractingDMC, wm, actor, args: Args, device, global_step: int, video_dir, progress, run_eta) -> list:
    """--eval-episodes episodes with the policy's mode; with a video_dir, the first one's frames as eval_{step}.mp4.
    run_eta() is the run's ETA for the progress lines (None: the evaluation is the rest of the run)."""
    returns, start, n, length = [], time.time(), args.eval_episodes, args.episode_length
    for episode in range(n):
        obs, done, total, latent, frames = env.reset(), False, 0.0, initial_latent(args, env.action_dim, device), []
        while not done:
            if video_dir is not None and episode == 0:
                frames.append(obs.transpose(1, 2, 0))
            latent = act(wm, actor, latent, obs, args, device, explore=False)
            obs, reward, done, _ = env.step(latent[2][0].cpu().numpy())
            total += reward
            if progress.due():  # an evaluation renders thousands of frames
                left = eta(episode * length + env.t, n * length, start)
                run = run_eta() if run_eta else left
                print(f"  eval episode {episode + 1}/{n}, env step {env.t}/{length}, eval ETA {left}, run ETA {run}")
        returns.append(total)
        if frames:
            write_video(video_dir / f"eval_{global_step}.mp4", frames)
    print(f"eval global_step={global_step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {n} episodes")
    return returns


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


def check_args(args: Args) -> None:
    """Stop with one clear line on bad input, before any work is done."""
    if problems := out_of_bounds(args):  # the checks below assume every value is in range
        fail("; ".join(problems))
    a, ckpt, frames = args, args.checkpoint, (args.chunk_length + 1) * args.action_repeat
    if not a.eval_only:  # --eval-only takes --env and the sizes from its checkpoint
        try:
            parse_env(a.env)
        except ValueError as err:
            problems.append(str(err))
    dir_kind = {"davis": "a DAVIS 2017 JPEGImages/480p folder", "folder": "a folder of videos"}.get(a.background)
    rules = [
        (not a.eval_only and a.learning_starts // a.action_repeat <= a.chunk_length,
         f"--learning-starts must be at least {frames} (more than --chunk-length {a.chunk_length} x --action-repeat "
         f"{a.action_repeat} env steps, so a batch can be sampled), got {a.learning_starts}"),
        (a.eval_backgrounds == "held-out" and a.background == "procedural" and a.num_videos < 2, "--eval-backgrounds "
         f"held-out needs at least 2 videos, one held out: --num-videos must be at least 2, got {a.num_videos}"),
        (a.buffer_size <= a.chunk_length, f"--buffer-size must be at least {a.chunk_length + 1} (more than "
         f"--chunk-length {a.chunk_length}), got {a.buffer_size}"),
        (a.track and importlib.util.find_spec("wandb") is None,
         "--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"),
        (ckpt is not None and not a.eval_only,
         f"--checkpoint {ckpt} is read only with --eval-only (to continue a run: --resume --run-dir)"),
        (dir_kind and (a.background_dir is None or not os.path.isdir(a.background_dir)),
         f"--background {a.background} needs --background-dir pointing to {dir_kind}, got {a.background_dir}"),
        (a.resume and (a.run_dir is None or not os.path.isfile(Path(a.run_dir, "checkpoint.pt"))),
         f"--resume needs --run-dir holding a checkpoint.pt (none in {a.run_dir})"),
        (not (a.resume or a.eval_only) and a.run_dir and os.path.isfile(Path(a.run_dir, "checkpoint.pt")),
         f"--run-dir {a.run_dir} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir"),
        (a.eval_only and ckpt is None, "--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt"),
    ]  # fmt: skip
    if problems := problems + [message for bad, message in rules if bad]:
        fail("; ".join(problems))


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


def load_weights(networks: dict, ckpt: dict, flag: str, path) -> None:
    """Load a file read_checkpoint accepted into the networks, or stop with one line if it does not fit or is not finite."""
    try:
        for k, net in networks.items():
            net.load_state_dict(ckpt[k])
    except (RuntimeError, KeyError, TypeError, AttributeError) as err:  # load_state_dict's missing / mis-shaped keys
        detail = " ".join(line.strip() for line in str(err).splitlines()[:2])  # e.g. "... for Actor: size mismatch ..."
        fail(f"{flag} {path}: its weights do not fit the networks of its own args ({detail})")
    if bad := first_nonfinite(networks):
        fail(f"{flag} {path}: holds non-finite parameters ({bad})")


def training_state(networks: dict, optimizers: dict, log_lagrange, buffer, envs, loop: list, args: Args) -> dict:
    """What checkpoint.pt holds: the networks, optimisers and dual, every RNG, the loop's counters [and the buffer]."""
    state = {k: net.state_dict() for k, net in networks.items()} | {"args": asdict(args), "global_step": loop[0]}
    state |= {"optimizers": {k: opt.state_dict() for k, opt in optimizers.items()}, "log_lagrange": log_lagrange.detach()}
    state |= {"rng": rng_state(envs), "loop": loop}
    return state | ({"buffer": buffer.state_dict()} if args.checkpoint_buffer else {})


def restore(ckpt: dict, networks: dict, optimizers: dict, log_lagrange, buffer, envs, path: Path) -> list:
    """Load a checkpoint.pt into the run's objects; returns the loop's counters."""
    load_weights(networks, ckpt, "--resume", path)
    for k, opt in optimizers.items():
        opt.load_state_dict(ckpt["optimizers"][k])
    log_lagrange.data.copy_(ckpt["log_lagrange"])
    if "buffer" in ckpt:
        buffer.load_state_dict(ckpt["buffer"])
    set_rng_state(ckpt["rng"], envs)
    print(f"resumed from {path} at global_step={ckpt['global_step']}")
    return ckpt["loop"]


def atomic_write(path: Path, write) -> None:
    """write(tmp), then rename it to path: a kill mid-write leaves the previous file, an interrupted write no tmp file."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")  # the suffix kept: OpenCV picks a video's container by it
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


def write_video(path: Path, frames: list) -> None:
    """An mp4 of the observations, upscaled 4x (nearest) so that the distraction can be seen."""
    import cv2  # opencv-python-headless, a project dependency; imported only when --capture-video is set

    path.parent.mkdir(exist_ok=True)
    size = (4 * frames[0].shape[1], 4 * frames[0].shape[0])

    def write(tmp: Path):
        out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 25, size)
        for f in frames:
            out.write(cv2.resize(f[:, :, ::-1], size, interpolation=cv2.INTER_NEAREST))
        out.release()

    atomic_write(path, write)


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


def check_memory(args: Args, action_dim: int) -> None:
    """Stop with one line when the parameters with their gradients and Adam's two moments (16 bytes each) and the
    replay buffer exceed this machine's memory; the networks are built on the meta device, inside fork_rng."""
    feat, gib = args.deter_size + args.stoch_size, 2**30
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        nets = (WorldModel(args, action_dim), Actor(feat, args.hidden_size, action_dim), mlp(feat, args.hidden_size, 3, 1))
    params = sum(p.numel() for net in nets for p in net.parameters())
    row = OBS_BYTES + 4 * action_dim + 8  # a transition: uint8 pixels, float32 action, reward and done
    model, buffer, memory = 16 * params, args.buffer_size * row, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if model + buffer > memory:  # numpy or torch would raise a MemoryError, or the OOM killer strike
        fits = max(memory - model, 0) // row
        lower = f"--buffer-size to at most {fits}" if buffer > model else "--deter-size, --hidden-size or --stoch-size"
        fail(
            f"this run needs {(model + buffer) / gib:.1f} GiB before activations ({params / 1e6:.2f}M parameters with their "
            f"gradients and Adam state {model / gib:.1f} GiB, --buffer-size {args.buffer_size} {buffer / gib:.1f} GiB), "
            f"more than this machine's {memory / gib:.1f} GiB of memory: lower {lower}"
        )


np_to_saved = lambda s: [s[0], torch.from_numpy(s[1].copy()), *s[2:]]  # a numpy RandomState's state, as torch.load takes it
saved_to_np = lambda s: (s[0], s[1].numpy(), *s[2:])


def rng_state(envs) -> dict:
    """Every RNG the run draws from: python, numpy, torch (cuda) and the environments' task and background RNGs."""
    state = {"python": random.getstate(), "numpy": np_to_saved(np.random.get_state()), "torch": torch.get_rng_state()}
    state["envs"] = [e.rng_state() for e in envs]
    return state | ({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {})


def set_rng_state(state: dict, envs) -> None:
    random.setstate(state["python"])
    np.random.set_state(saved_to_np(state["numpy"]))
    torch.set_rng_state(state["torch"])
    for e, s in zip(envs, state["envs"]):
        e.set_rng_state(s)
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def first_nonfinite(modules: dict) -> str | None:
    """the name of the first parameter with a NaN or an inf (e.g. "model.encoder.0.weight"), or None"""
    return next((f"{m}.{n}" for m, mod in modules.items() for n, p in mod.named_parameters() if not p.isfinite().all()), None)


def stop_nonfinite(what: str, update: int, global_step: int, run_dir: Path):
    kept = "checkpoint.pt holds the last good state" if (run_dir / "checkpoint.pt").is_file() else "no checkpoint was written"
    fail(f"non-finite {what} at update {update} (global_step={global_step}); {kept}")


class Progress:
    """A progress line at most every `interval` seconds (due()); eta() is a phase's time left at its measured rate."""

    def __init__(self, interval: float):
        self.interval, self.last = interval, time.time()

    def due(self, force: bool = False) -> bool:
        if due := force or time.time() - self.last >= self.interval:
            self.last = time.time()
        return due


class RunETA:
    """The run's time left at two measured rates: wall time per env step since global step `step`, and per gradient step."""

    def __init__(self, args: Args, step: int, start: float):
        self.args, self.start, self.step, self.train_s, self.grad_steps = args, start, step, 0.0, 0

    def __call__(self, global_step: int, next_train: int, grad_left: int = 0, phase_s: float = 0.0, phase_done: int = 0):
        a, train_s, grad_steps = self.args, self.train_s + phase_s, self.grad_steps + phase_done
        grad_left += max(0, (a.total_timesteps - next_train) // a.train_every + 1) * a.train_steps  # the phases to come
        if global_step <= self.step or (grad_left and not grad_steps):
            return "?"  # no gradient step timed yet
        env_s = (time.time() - self.start - train_s) / (global_step - self.step)
        return hms(env_s * (a.total_timesteps - global_step) + (train_s / grad_steps if grad_steps else 0.0) * grad_left)


def hms(seconds: float | None) -> str:
    s = int(max(seconds, 0)) if seconds is not None and math.isfinite(seconds) else None
    return "?" if s is None else f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def eta(done: float, total: float, since: float) -> str:
    """the time left for `total` at the rate of `done` since `since` (a time.time()), as h:mm:ss"""
    return hms((total - done) * (time.time() - since) / done if done > 0 else None)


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
    args = tyro.cli(Args)
    check_args(args)
    sys.stdout.reconfigure(line_buffering=True)  # progress lines reach a log file as they are printed
    if args.eval_only:  # the networks' shape comes from the checkpoint, the rest from the command line
        ckpt = read_checkpoint(args.checkpoint, "--checkpoint", MODEL_KEYS)
        vars(args).update({k: v for k, v in ckpt["args"].items() if k not in EVAL_FROM_CLI})
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", STATE_KEYS) if args.resume else None
    if resumed:
        check_resume(resumed["args"], args)
    stop_on_signals(run_dir, args.eval_only)  # already here: reading DAVIS's videos takes a while
    # the videos and envs (their own seeded RNGs) and the memory check before the run dir: a bad path leaves nothing
    env, eval_env, n_train_videos, n_eval_videos = make_envs(args)
    action_dim = env.action_dim
    if not args.eval_only:
        check_memory(args, action_dim)
    make_run_dir(run_dir)
    if args.track:
        import wandb

        kw = dict(config=vars(args), name=run_dir.name, sync_tensorboard=True, save_code=True)
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, **kw)
    # a resume drops the events logged after the checkpoint; those of its own step were logged before it was written
    writer = SummaryWriter(str(run_dir), purge_step=resumed["global_step"] + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = False
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    machine_info = machine(device, args.bf16)

    wm = WorldModel(args, action_dim).to(device)
    actor = Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim).to(device)
    value = mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1).to(device)
    networks = {"world_model": wm, "actor": actor, "value": value}  # the keys they are saved under
    name = "RePo + PLSM" if args.plsm else "RePo"  # PLSM: the run's name
    print(
        f"{name} on {args.env} ({args.background} backgrounds, {args.background_key} key: {n_train_videos} train videos, "
        f"eval on {n_eval_videos} {args.eval_backgrounds} ones), device {device}, run dir {run_dir}"
    )
    global_step, eval_curve, skipped, last_eval, wall_before, start_time = 0, [], 0, None, 0.0, time.time()
    video_dir, progress = run_dir / "videos" if args.capture_video else None, Progress(args.progress_interval)
    if args.eval_only:
        load_weights(networks, ckpt, "--checkpoint", args.checkpoint)
        global_step, run_eta = ckpt["global_step"], None
    else:
        model_opt = torch.optim.Adam(wm.parameters(), lr=args.model_lr)
        actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
        value_opt = torch.optim.Adam(value.parameters(), lr=args.value_lr)
        log_lagrange = torch.tensor(math.log(args.init_lagrange), device=device, requires_grad=True)
        lagrange_opt = torch.optim.Adam([log_lagrange], lr=args.lagrange_lr)  # RePo's dual step, on log(lambda)
        optimizers = {"model": model_opt, "actor": actor_opt, "value": value_opt, "lagrange": lagrange_opt}
        buffer = SequenceBuffer(args.buffer_size, (3, 64, 64), action_dim)
        next_train, updates, episode, refill_until = args.learning_starts, 0, 0, 0
        if resumed:
            loop = restore(resumed, networks, optimizers, log_lagrange, buffer, (env, eval_env), run_dir / "checkpoint.pt")
            global_step, next_train, updates, episode, skipped, eval_curve, wall_before = loop
            refill_until = 0 if "buffer" in resumed else global_step + args.learning_starts  # refill, then train again
        next_eval = args.eval_freq * (len(eval_curve) + 1) or math.inf  # eval_curve: the evaluations so far
        next_ckpt = (global_step // args.checkpoint_freq + 1) * args.checkpoint_freq if args.checkpoint_freq else math.inf
        run_eta, done, episode_return = RunETA(args, global_step, start_time), True, None

        # TRY NOT TO MODIFY: start the game
        while global_step < args.total_timesteps:
            if done:
                obs, done, ret, episode_len = env.reset(), False, 0.0, 0
                latent = initial_latent(args, action_dim, device)
            # ALGO LOGIC: put action logic here
            if global_step < args.learning_starts:
                action = np.random.uniform(-1, 1, action_dim).astype(np.float32)
            else:
                latent = act(wm, actor, latent, obs, args, device, explore=True)
                action = latent[2][0].cpu().numpy()
            next_obs, reward, done, taken = env.step(action)
            buffer.add(obs, action, reward, float(done))
            obs, ret, episode_len = next_obs, ret + reward, episode_len + taken
            global_step += taken
            sps = int((global_step - run_eta.step) / (time.time() - run_eta.start))
            if done:
                episode, episode_return = episode + 1, ret
                writer.add_scalar("charts/episodic_return", episode_return, global_step)
                writer.add_scalar("charts/episodic_length", episode_len, global_step)
                writer.add_scalar("charts/SPS", sps, global_step)
            if progress.due(force=global_step >= args.total_timesteps):  # the prefill and the episodes render every step
                last = "-" if episode_return is None else f"{episode_return:.1f}"  # - until an episode ends
                since = run_eta.step, run_eta.start
                prefill = f" (prefill ETA {eta(global_step - since[0], args.learning_starts - since[0], since[1])})"
                prefill = prefill if global_step < args.learning_starts else ""
                left = run_eta(global_step, next_train)
                print(f"global_step={global_step}{prefill} episode={episode} episodic_return={last} SPS={sps} run ETA {left}")

            # ALGO LOGIC: training
            if global_step >= next_train:
                next_train += args.train_every
                if global_step >= refill_until:
                    sums, count, phase_start = {}, 0, time.time()
                    for i in range(args.train_steps):
                        if i and progress.due():  # a phase is the run's longest stretch without a line
                            phase_s, n = time.time() - phase_start, args.train_steps
                            left = run_eta(global_step, next_train, n - i, phase_s, i)
                            print(
                                f"  gradient step {i}/{n} at global_step={global_step}, {phase_s / i:.1f} s/step, "
                                f"phase ETA {eta(i, n, phase_start)}, run ETA {left}"
                            )
                        batch = buffer.sample(args.batch_size, args.chunk_length)
                        o, a, r, d = (torch.from_numpy(x).to(device) for x in batch)
                        with autocast(args, device):
                            terms, stats, (belief, state) = model_losses(wm, log_lagrange, o, a, r, d, args)
                        model_loss = sum(terms.values())
                        if args.skip_nonfinite and not torch.isfinite(model_loss):
                            skipped += 1
                            writer.add_scalar("charts/skipped_batches", skipped, global_step)  # rare: logged when it happens
                            continue
                        optimize(model_opt, model_loss, wm.parameters(), args.grad_clip)
                        lagrange_loss = dual_step(log_lagrange, lagrange_opt, stats["kl_div"] - args.target_kl)
                        with autocast(args, device):
                            behaviour = behaviour_losses(wm, actor, value, belief, state, args)  # with the updated model
                        if args.skip_nonfinite and not all(torch.isfinite(v) for v in behaviour.values()):
                            skipped += 1
                            writer.add_scalar("charts/skipped_batches", skipped, global_step)
                            continue
                        actor_params = list(actor.parameters())  # the model and value stay frozen in the actor's step
                        optimize(actor_opt, behaviour["actor_loss"], actor_params, args.grad_clip, inputs=actor_params)
                        optimize(value_opt, behaviour["value_loss"], value.parameters(), args.grad_clip)
                        logged = {**terms, "model_loss": model_loss, **behaviour, **stats, "lagrange_loss": lagrange_loss}
                        logged["lagrange_multiplier"] = log_lagrange.detach().exp()
                        sums, count = {k: v.detach() + sums.get(k, 0) for k, v in logged.items()}, count + 1
                    run_eta.train_s += time.time() - phase_start
                    run_eta.grad_steps += args.train_steps
                    updates += args.train_steps
                    if not count:  # --skip-nonfinite skipped every step of the phase: the run has diverged
                        stop_nonfinite(f"losses in all {args.train_steps} steps of the phase", updates, global_step, run_dir)
                    means = dict(zip(sums, (torch.stack(list(sums.values())) / count).tolist()))  # one sync per phase
                    if bad := ", ".join(k for k, v in means.items() if not math.isfinite(v)):  # the terms first
                        stop_nonfinite(f"{bad} (a training phase's mean)", updates, global_step, run_dir)
                    for k, v in means.items():
                        writer.add_scalar(f"stats/{k}" if k.endswith("_norm") else f"losses/{k}", v, global_step)
                    if bad := first_nonfinite(networks):  # e.g. a finite loss with an infinite gradient
                        stop_nonfinite(f"parameter {bad}", updates, global_step, run_dir)

            if global_step >= next_eval:
                next_eval += args.eval_freq
                left = lambda g=global_step, n=next_train: run_eta(g, n)  # the run's ETA at this evaluation
                returns = evaluate(eval_env, wm, actor, args, device, global_step, video_dir, progress, left)
                last_eval = (global_step, returns)
                eval_curve.append([global_step, float(np.mean(returns))])
                writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)

            if done and global_step >= next_ckpt and global_step < args.total_timesteps:  # at episode ends only
                next_ckpt = (global_step // args.checkpoint_freq + 1) * args.checkpoint_freq
                wall = wall_before + time.time() - start_time
                if args.checkpoint_buffer:
                    gib = len(buffer) * OBS_BYTES / 2**30
                    print(
                        f"writing {run_dir / 'checkpoint.pt'} with the replay buffer's {len(buffer)} transitions "
                        f"({gib:.2f} GiB of observations), run ETA {run_eta(global_step, next_train)}"
                    )
                loop = [global_step, next_train, updates, episode, skipped, eval_curve, wall]
                state = training_state(networks, optimizers, log_lagrange, buffer, (env, eval_env), loop, args)
                save_checkpoint(run_dir / "checkpoint.pt", state)

        if args.save_model:
            model_pt, nets = run_dir / "model.pt", {k: net.state_dict() for k, net in networks.items()}
            save_checkpoint(model_pt, {"args": asdict(args), **nets, "global_step": global_step})
            print(f"model saved to {model_pt}")
            load_weights(networks, read_checkpoint(model_pt, "--save-model", MODEL_KEYS), "--save-model", model_pt)
    train_time = time.time() - start_time

    if last_eval and last_eval[0] == global_step:
        eval_returns = last_eval[1]  # the periodic evaluation at the last step is the final one
    else:
        eval_returns = evaluate(eval_env, wm, actor, args, device, global_step, video_dir, progress, None)
        eval_curve.append([global_step, float(np.mean(eval_returns))])
        writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
    sps = (global_step - run_eta.step) / train_time if run_eta else 0.0
    mean, std, returns = float(np.mean(eval_returns)), float(np.std(eval_returns)), [float(x) for x in eval_returns]
    summary = dict(script=SCRIPT, env=args.env, seed=args.seed, plsm=args.plsm, beta=args.beta, global_step=global_step)
    summary |= dict(wall_time_s=wall_before + time.time() - start_time, sps=sps, args=asdict(args), machine=machine_info)
    summary |= dict(eval_return_mean=mean, eval_return_std=std, eval_returns=returns, eval_curve=eval_curve)
    summary |= {k: getattr(args, k) for k in ("background", "background_key", "eval_backgrounds")}
    summary |= dict(skipped_batches=skipped, eval_truncated=0)  # no step cap: every eval episode runs to --episode-length
    write_json(run_dir / "summary.json", summary)
    print(f"wrote {run_dir / 'summary.json'}")
    writer.close()
    if args.track:
        wandb.finish()
