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
    """if toggled, this experiment will be tracked with Weights and Biases (needs wandb: pip install wandb, or
    pip install -e '.[track]')"""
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
    """write the whole training state to {run_dir}/checkpoint.pt every N env steps, at the next episode end,
    atomically (0: never). Ctrl-C / SIGTERM stop the run and fall back to the last periodic checkpoint (none is
    written on the spot). The default, every 1000-step episode of the default config, loses at most about 10 minutes
    on a 2-core CPU (the episode and its training phase of 100 gradient steps, about 6 s each; 4 minutes more when an
    evaluation was running), far less on a GPU"""
    checkpoint_buffer: bool = False
    """also keep the replay buffer in checkpoint.pt, so that a resumed run matches an unbroken one exactly. Off by
    default: at the default 500k transitions it reaches 5.7 GiB of pixels (10-34 s per write on a 2-core machine);
    checkpoint.pt then holds the networks, optimisers, RNGs and counters (19 MB), and a resumed run refills the buffer
    with the current policy for --learning-starts env steps before training again, so it no longer matches"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt"""
    skip_nonfinite: bool = False
    """skip a gradient step whose loss is not finite (counted in charts/skipped_batches) instead of stopping; this
    checks every step, one host sync each"""
    bf16: bool = False
    """autocast the matmuls and convolutions to bfloat16 (a CPU's AMX units, a GPU's tensor cores); master weights,
    Adam's state, the losses, KL, lambda-returns and the dual stay fp32. The paper's precision, the default, is fp32"""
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
    """distracting background videos: procedural (generated offline by datasets.py), davis (the paper's DAVIS
    2017), folder (any folder of videos or image sequences), none (plain DMC)"""
    background_dir: str | None = None
    """--background davis: a DAVIS 2017 JPEGImages/480p folder; --background folder: a folder of videos"""
    background_key: Literal["reference", "all-planes"] = "reference"
    """which pixels show the video. reference: as RePo's colour key on its suite, the sky everywhere, the floor too
    except on walker, hopper, cheetah and stacker, whose floor is RePo's grey grid and stays; all-planes: the sky
    and every plane (all floors, reacher's arena border), on the stock blue floor (this script's earlier choice)"""
    eval_backgrounds: Literal["train", "held-out"] = "train"
    """videos of the evaluation episodes: train (the reference's: its eval env copies the training source) or
    held-out (videos never trained on)"""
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
    plsm: bool = True  # PLSM:
    """PLSM: the GRU input is built from a query h = f(s, a) with beta * ||h||^2; --no-plsm is the original RePo"""
    beta: float = 1e-7  # PLSM:
    """weight of the PLSM regulariser beta * ||h||^2 (the paper: 1e-7 on every task)"""
    query_dim: int = 30  # PLSM:
    """|h|, the query network's output size"""
    query_sees_belief: bool = False  # PLSM:
    """let the query also see the deterministic belief, h = f(b, s, a); default h = f(s, a)"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/repo_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294957295]",  # numpy / dm_control seeds are < 2^32, and the eval env's seed adds 10000
    "episode_length": "[1, 1000]",  # DMC ends every task's episodes at 1000 env steps (lqr aside)
    "chunk_length": "[2, inf)",  # a chunk's first step only starts the filter: losses need a second one
    "horizon": "[3, inf)",  # lambda-returns need two imagined steps
    "beta": "[0, inf)",  # PLSM:
    "checkpoint_freq": "[0, inf)", "progress_interval": "[0, inf)", "action_repeat": "[1, inf)", "num_videos": "[1, inf)",
    "video_frames": "[1, inf)", "total_timesteps": "[1, inf)", "learning_starts": "[0, inf)", "buffer_size": "[1, inf)",
    "train_every": "[1, inf)", "train_steps": "[1, inf)", "batch_size": "[1, inf)", "gamma": "(0, 1]",
    "gae_lambda": "[0, 1]", "model_lr": "(0, inf)", "actor_lr": "(0, inf)", "value_lr": "(0, inf)", "grad_clip": "(0, inf)",
    "action_entropy": "[0, inf)", "target_kl": "(0, inf)", "kl_balance": "[0, 1]", "init_lagrange": "(0, inf)",
    "lagrange_lr": "(0, inf)", "deter_size": "[1, inf)", "stoch_size": "[1, inf)", "hidden_size": "[1, inf)",
    "eval_freq": "[0, inf)", "eval_episodes": "[1, inf)", "query_dim": "[1, inf)",
}  # fmt: skip
OBS_BYTES = 3 * 64 * 64  # one uint8 observation in the replay buffer
SHAPING_ARGS = ("env", "action_repeat", "deter_size", "stoch_size", "hidden_size", "probe_decoder", "plsm", "query_dim",
                "query_sees_belief")  # fmt: skip
RESUME_ARGS = ("seed", "episode_length", "background", "background_dir", "background_key", "eval_backgrounds", "num_videos",
               "video_frames", "learning_starts", "buffer_size", "train_every", "train_steps", "batch_size", "chunk_length",
               "horizon", "gamma", "gae_lambda", "model_lr", "actor_lr", "value_lr", "grad_clip", "action_entropy",
               "target_kl", "kl_balance", "init_lagrange", "lagrange_lr", "beta", "eval_freq", "eval_episodes",
               "checkpoint_buffer")  # fmt: skip
MODEL_KEYS = ("args", "world_model", "actor", "value", "global_step")  # what --eval-only needs, in both files
STATE_KEYS = ("args", "world_model", "actor", "value", "optimizers", "log_lagrange", "rng", "global_step")


def parse_env(name: str) -> tuple[str, str]:
    """DOMAIN-TASK split at the first '-', cup an alias of ball_in_cup; finger-turn-hard matches finger-turn_hard."""
    from dm_control import suite

    domain, _, task = name.partition("-")
    domain = {"cup": "ball_in_cup"}.get(domain, domain)
    for candidate in (task, task.replace("-", "_")):
        if (domain, candidate) in suite.ALL_TASKS:
            return domain, candidate
    names = {f"{d}-{t}".lower(): f"{d}-{t}" for d, t in suite.ALL_TASKS} | {"cup-catch": "cup-catch"}
    close = [names[n] for n in difflib.get_close_matches(name.lower(), names, n=3, cutoff=0.6)]
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    raise ValueError(f"--env {name} is not a DMC task{hint} (every choice: python repo_plsm.py --help, "
                     "docs/repo_plsm.md#usage)")  # fmt: skip


def fail(message: str):
    raise SystemExit(f"repo_plsm.py: error: {message}")


def out_of_bounds(args: Args) -> list[str]:
    """One message for each numeric flag outside its BOUNDS interval, or not finite (NaN fails every comparison)."""
    problems = []
    for name, interval in BOUNDS.items():
        low, high = (float(end) for end in interval[1:-1].split(","))
        value = getattr(args, name)
        above = low < value if interval[0] == "(" else low <= value
        below = value < high if interval[-1] == ")" else value <= high
        if not (above and below and math.isfinite(value)):
            kind = "a finite number" if isinstance(value, float) else "an integer"
            problems.append(f"--{name.replace('_', '-')} must be {kind} in {interval}, got {value}")
    return problems


def check_args(args: Args) -> None:
    """Stop with one clear line on bad input, before any work is done."""
    problems = out_of_bounds(args)
    if problems:  # the checks below assume every value is in range
        fail("; ".join(problems))
    if not args.eval_only:  # --eval-only takes --env and the sizes from its checkpoint
        try:
            if parse_env(args.env)[0] == "lqr":
                problems.append(f"--env {args.env}: lqr's actions are unbounded (+-1e10), the policy's [-1, 1] is scaled "
                                "onto them and the rewards overflow; pick another task")  # fmt: skip
        except ValueError as err:
            problems.append(str(err))
        if args.learning_starts // args.action_repeat <= args.chunk_length:  # the prefill must hold one chunk
            problems.append(f"--learning-starts must be at least {(args.chunk_length + 1) * args.action_repeat} (more than "
                            f"--chunk-length {args.chunk_length} x --action-repeat {args.action_repeat} env steps, so a "
                            f"batch can be sampled), got {args.learning_starts}")  # fmt: skip
    if args.eval_backgrounds == "held-out" and args.background == "procedural" and args.num_videos < 2:
        problems.append("--eval-backgrounds held-out needs at least 2 videos, one held out: --num-videos must be at "
                        f"least 2, got {args.num_videos}")  # fmt: skip
    if args.buffer_size <= args.chunk_length:
        problems.append(f"--buffer-size must be at least {args.chunk_length + 1} (more than --chunk-length "
                        f"{args.chunk_length}), got {args.buffer_size}")  # fmt: skip
    if args.track and importlib.util.find_spec("wandb") is None:
        problems.append("--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')")
    if args.checkpoint is not None and not args.eval_only:
        problems.append(f"--checkpoint {args.checkpoint} is read only with --eval-only (to continue a run: --resume "
                        "--run-dir)")  # fmt: skip
    expected = {"davis": "a DAVIS 2017 JPEGImages/480p folder", "folder": "a folder of videos"}.get(args.background)
    if expected and (args.background_dir is None or not Path(args.background_dir).is_dir()):
        problems.append(f"--background {args.background} needs --background-dir pointing to {expected}, "
                        f"got {args.background_dir}")  # fmt: skip
    if args.resume and (args.run_dir is None or not Path(args.run_dir, "checkpoint.pt").is_file()):
        problems.append(f"--resume needs --run-dir holding a checkpoint.pt (none in {args.run_dir})")
    if args.eval_only and (args.checkpoint is None or not Path(args.checkpoint).is_file()):
        what = "a directory" if args.checkpoint and Path(args.checkpoint).is_dir() else "no such file"
        problems.append(f"--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt, got {args.checkpoint}"
                        + (f" ({what})" if args.checkpoint else ""))  # fmt: skip
    if problems:
        fail("; ".join(problems))


# TRY NOT TO MODIFY: the environment
GREY_FLOOR_DOMAINS = ("walker", "hopper", "cheetah", "stacker")  # RePo's suite includes materials_white_floor.xml here
SUPERSAMPLE = 4  # the segmentation render's resolution, per side, over the observation's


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
    train, held_out = datasets.background_videos(args.background, args.background_dir, 64, args.num_videos,
                                                 args.video_frames, seed=0, data_dir=args.data_dir)  # fmt: skip
    if args.eval_backgrounds == "held-out" and held_out is train:  # datasets.py's split of a single video
        raise ValueError(f"--eval-backgrounds held-out needs at least 2 videos, one held out: {args.background_dir} has 1")
    return train, (train if args.eval_backgrounds == "train" else held_out)


class DistractingDMC:
    """A DMC task from uint8 (3, 64, 64) pixels (camera 2 for quadruped, else 0; actions in [-1, 1]), with action
    repeat, a step limit and a grayscale video background: a random video and start frame per episode, one frame per
    env step, rendered once per agent step, after the last repeat."""

    def __init__(self, name: str, seed: int, videos: list, action_repeat: int, episode_length: int, size: int = 64,
                 key: str = "reference"):  # fmt: skip
        from dm_control import suite

        domain, task = parse_env(name)
        self.env = suite.load(domain, task, task_kwargs={"random": seed})
        self.camera = 2 if domain == "quadruped" else 0
        spec = self.env.action_spec()
        self.low, self.high, self.action_dim = spec.minimum, spec.maximum, spec.shape[0]
        self.videos, self.repeat, self.limit, self.size = videos, action_repeat, episode_length, size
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
        kind, keys, pos, has_gauss, cached = self.env.task.random.get_state()
        return {"task": [kind, torch.from_numpy(keys.copy()), pos, has_gauss, cached], "bg": self.bg_rng.bit_generator.state}

    def set_rng_state(self, state: dict) -> None:
        kind, keys, pos, has_gauss, cached = state["task"]
        self.env.task.random.set_state((kind, keys.numpy(), pos, has_gauss, cached))
        self.bg_rng.bit_generator.state = state["bg"]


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
        n = len(self)  # views, not copies: torch.save writes only the filled rows, and 6 GB are not duplicated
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
        self.convs = Sequential(
            nn.Conv2d(3, 32, 4, stride=2), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 128, 4, stride=2), nn.ReLU(),
            nn.Conv2d(128, 256, 4, stride=2), nn.ReLU(),
        )  # fmt: skip

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # channels_last: faster on this CPU in fp32 and bf16 alike (docs/repo_plsm.md, Speed); the values are the same
        return self.convs(obs.contiguous(memory_format=torch.channels_last)).flatten(1)


class Decoder(nn.Module):
    """Dreamer's deconv decoder, used by RePo only as a probe on detached features (--probe-decoder)."""

    def __init__(self, feat_dim: int):
        super().__init__()
        self.fc = nn.Linear(feat_dim, 1024)
        self.deconvs = nn.Sequential(
            nn.ConvTranspose2d(1024, 128, 5, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(128, 64, 5, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(64, 32, 6, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(32, 3, 6, stride=2),
        )  # fmt: skip

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.deconvs(self.fc(feat)[:, :, None, None]).to(feat.dtype)


class RSSM(nn.Module):
    """RePo's Gaussian TransitionModel (rssm.py): GRU belief, prior p(s|b), posterior q(s|b, embed), min std 0.1; the
    PLSM query is h = f(s, a), or f(b, s, a) with --query-sees-belief (the equations: this file's docstring)."""

    def __init__(self, action_dim: int, deter: int, stoch: int, hidden: int, embed: int, plsm: bool, query_dim: int,
                 query_sees_belief: bool):  # fmt: skip
        super().__init__()
        self.stoch, self.query_sees_belief, self.query = stoch, query_sees_belief, None
        if plsm:  # PLSM:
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
        return b, h

    @staticmethod
    def gaussian(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std = out.chunk(2, -1)
        return mean, F.softplus(std) + 0.1

    def observe(self, embeds, actions, nonterms, belief, state) -> dict:
        """Filter a sequence: b_{t+1} from (b_t, s_t masked by nonterm_t, a_t), s_{t+1} ~ q(. | b_{t+1}, e_{t+1}).
        Inputs are time-major (T, B, .): embeds of o_1..o_T, actions and nonterms of steps 0..T-1."""
        out = {k: [] for k in ("belief", "state", "prior_mean", "prior_std", "post_mean", "post_std", "h")}
        for t in range(actions.shape[0]):
            belief, h = self.belief_step(belief, state * nonterms[t], actions[t])
            prior_mean, prior_std = self.gaussian(self.fc_prior(belief))
            post_mean, post_std = self.gaussian(self.fc_posterior(torch.cat([belief, embeds[t]], -1)))
            state = post_mean + post_std * torch.randn_like(post_mean)
            for k, v in zip(out, (belief, state, prior_mean, prior_std, post_mean, post_std, h)):
                out[k].append(v)
        return {k: torch.stack(v) if v[0] is not None else None for k, v in out.items()}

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
        feat = args.deter_size + args.stoch_size
        self.encoder = Encoder()
        self.rssm = RSSM(action_dim, args.deter_size, args.stoch_size, args.hidden_size, 1024, args.plsm, args.query_dim,
                         args.query_sees_belief)  # fmt: skip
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
    if post["h"] is not None:  # PLSM:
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
        belief, _ = wm.rssm.belief_step(belief, state, action)
        mean, std = wm.rssm.gaussian(wm.rssm.fc_posterior(torch.cat([belief, embed], -1)))
        state = mean + std * torch.randn_like(mean)
        feat = torch.cat([belief, state], -1)
        action = actor.sample(feat) if explore else actor.mode(feat)
    return belief, state, action


def initial_latent(args: Args, action_dim: int, device) -> tuple:
    return tuple(torch.zeros(1, n, device=device) for n in (args.deter_size, args.stoch_size, action_dim))


def evaluate(env: DistractingDMC, wm, actor, args: Args, device, video_dir: Path | None, global_step: int, progress,
             run_eta=None) -> list:  # fmt: skip
    """--eval-episodes episodes with the policy's mode; with a video_dir, the first one's frames as eval_{step}.mp4.
    run_eta() gives the run's ETA for the progress lines; None: the evaluation is the rest of the run."""
    returns, start = [], time.time()
    video_path = video_dir / f"eval_{global_step}.mp4" if video_dir else None
    for episode in range(args.eval_episodes):
        obs, done, total, latent, frames = env.reset(), False, 0.0, initial_latent(args, env.action_dim, device), []
        while not done:
            if video_path is not None and episode == 0:
                frames.append(obs.transpose(1, 2, 0))
            latent = act(wm, actor, latent, obs, args, device, explore=False)
            obs, reward, done, _ = env.step(latent[2][0].cpu().numpy())
            total += reward
            if progress.due():  # 15 episodes of 500 agent steps take minutes on a CPU
                done_steps, all_steps = episode * args.episode_length + env.t, args.eval_episodes * args.episode_length
                left = eta(done_steps, all_steps, start)
                print(f"  eval episode {episode + 1}/{args.eval_episodes}, env step {env.t}/{args.episode_length}, "
                      f"eval ETA {left}, run ETA {run_eta() if run_eta else left}", flush=True)  # fmt: skip
        returns.append(total)
        if frames:
            write_video(video_path, frames)
    return returns


def write_video(path: Path, frames: list) -> None:
    """An mp4 of the observations (upscaled 4x, nearest), so the distraction can be seen; written to a temporary
    file (OpenCV picks the container by its suffix) and renamed, so an interrupt leaves no half-written video."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 25, (4 * w, 4 * h))
        for f in frames:
            out.write(cv2.resize(f[:, :, ::-1], (4 * w, 4 * h), interpolation=cv2.INTER_NEAREST))
        out.release()
        if tmp.exists():  # OpenCV writes nothing where the codec is missing, as before
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_checkpoint(path, flag: str, keys: tuple) -> dict:
    """torch.load a model.pt or checkpoint.pt made by this script, or stop with one line naming the flag, the path and
    the problem."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError) as err:
        fail(f"{flag} {path}: cannot read it ({err.strerror})")
    except Exception as err:  # a corrupt or cut-short file: UnpicklingError, EOFError, RuntimeError, OSError, ...
        fail(f"{flag} {path}: corrupt, or not a checkpoint ({type(err).__name__})")
    made_by = ckpt.get("script") if isinstance(ckpt, dict) else None
    if made_by not in (None, "repo_plsm.py"):
        fail(f"{flag} {path}: made by {made_by}, not repo_plsm.py")
    saved_args = ckpt.get("args") if isinstance(ckpt, dict) else None
    if not isinstance(saved_args, dict) or any(k not in ckpt for k in keys) or set(saved_args) != set(asdict(Args())):
        fail(f"{flag} {path}: not a checkpoint of this version of repo_plsm.py (made by another script or an older version)")
    return ckpt


def load_weights(networks: dict, ckpt: dict, flag: str, path) -> None:
    """load_states for the networks of a file read_checkpoint accepted, one line if its tensors do not fit them."""
    try:
        load_states(networks, ckpt)
    except (RuntimeError, KeyError, TypeError, AttributeError) as err:  # load_state_dict's missing / mis-shaped keys
        detail = " ".join(line.strip() for line in str(err).splitlines()[:2])  # e.g. "... for Actor: size mismatch ..."
        fail(f"{flag} {path}: its weights do not fit the networks of its own args ({detail})")


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary file, then rename: a kill during the write leaves the previous file intact, and an
    interrupted write (Ctrl-C, SIGTERM) removes its temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except OSError as err:  # e.g. the disk filled up during a run
        fail(f"--run-dir {path.parent}: cannot write {path.name} ({err.strerror or err})")
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: Path, obj: dict) -> None:
    """summary.json, atomically as save_checkpoint writes."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2))
        os.replace(tmp, path)
    except OSError as err:
        fail(f"--run-dir {path.parent}: cannot write {path.name} ({err.strerror or err})")
    finally:
        tmp.unlink(missing_ok=True)


def stop_on_signals(run_dir: Path) -> None:
    """Ctrl-C (SIGINT) and SIGTERM end the run within seconds, exit status 128 + the signal (130, 143), with one line
    naming the checkpoint to resume from. Nothing half-written stays: checkpoint.pt and summary.json are written to a
    temporary file and renamed, and an interrupted write removes its temporary file."""

    def stop(signum, frame):
        ckpt, argv = run_dir / "checkpoint.pt", [a for a in sys.argv[1:] if a != "--resume"]
        if "--run-dir" not in argv and not any(a.startswith("--run-dir=") for a in argv):
            argv += ["--run-dir", str(run_dir)]
        how = (f"resume from {ckpt} with: {shlex.join(['python', sys.argv[0], *argv, '--resume'])}" if ckpt.is_file()
               else "no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot be resumed")  # fmt: skip
        print(f"repo_plsm.py: interrupted by {signal.Signals(signum).name}; {how}", file=sys.stderr, flush=True)
        sys.exit(128 + signum)

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def make_run_dir(run_dir: Path) -> None:
    """Create --run-dir and check that it is writable, or stop with one line, removing the folders it created."""
    if run_dir.exists() and not run_dir.is_dir():
        fail(f"--run-dir {run_dir}: is a file, not a directory")
    created = [d for d in (run_dir, *run_dir.parents) if not d.exists()]  # deepest first
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / ".write_test").touch()
        (run_dir / ".write_test").unlink()
    except OSError as err:
        for d in created:
            if d.is_dir():
                d.rmdir()
        fail(f"--run-dir {run_dir}: cannot write to it ({err.strerror or err})")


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


def check_memory(args: Args, action_dim: int) -> None:
    """Stop with one line, before the model is built, when its parameters, gradients and Adam's two moments (4 x 4
    bytes per parameter, fp32) and the replay buffer exceed this machine's memory (activations come on top). The
    networks are built on the meta device inside fork_rng: no memory, and no RNG draw of the run changes."""
    feat = args.deter_size + args.stoch_size
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        nets = (WorldModel(args, action_dim), Actor(feat, args.hidden_size, action_dim), mlp(feat, args.hidden_size, 3, 1))
    params = sum(p.numel() for net in nets for p in net.parameters())
    row = OBS_BYTES + 4 * action_dim + 8  # a transition: uint8 pixels, float32 action, reward and done
    model_bytes, buffer_bytes = 16 * params, args.buffer_size * row
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if model_bytes + buffer_bytes > memory:  # numpy or torch would raise a MemoryError, or the OOM killer strike
        fits = max(memory - model_bytes, 0) // row
        lower = (f"lower --buffer-size to at most {fits}" if buffer_bytes > model_bytes
                 else "lower --deter-size, --hidden-size or --stoch-size")  # fmt: skip
        fail(f"this run needs {(model_bytes + buffer_bytes) / 2**30:.1f} GiB before activations ({params / 1e6:.2f}M "
             f"parameters with their gradients and Adam state {model_bytes / 2**30:.1f} GiB, --buffer-size "
             f"{args.buffer_size} {buffer_bytes / 2**30:.1f} GiB), more than this machine's {memory / 2**30:.1f} GiB of "
             f"memory: {lower}")  # fmt: skip


def rng_state() -> dict:
    """Every global RNG the run draws from, in types that torch.load(weights_only=True) accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "numpy": [kind, torch.from_numpy(keys.copy()), pos, has_gauss, cached],
             "torch": torch.get_rng_state()}  # fmt: skip
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy(), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_states(objects: dict, states: dict) -> None:
    for k, obj in objects.items():
        obj.load_state_dict(states[k])


def first_nonfinite(networks: dict) -> str | None:
    """The name of the first parameter holding a NaN or an infinity (e.g. world_model.reward.0.weight), one host sync."""
    named = [(f"{k}.{name}", p) for k, net in networks.items() for name, p in net.named_parameters()]
    finite = torch.stack([torch.isfinite(p).all() for _, p in named]).tolist()
    return next((name for (name, _), ok in zip(named, finite) if not ok), None)


def stop_diverged(what: str, global_step: int, checkpoint: Path | None) -> None:
    """Stop with one line saying what went non-finite; the last good checkpoint (this run's, or the one it resumed
    from) stays on disk."""
    kept = f"{checkpoint} holds the last good state" if checkpoint else "no checkpoint was written yet (see --checkpoint-freq)"
    fail(f"{what} at global_step {global_step}; {kept}")


def check_period(period: list, global_step: int, checkpoint: Path | None) -> list:
    """At an evaluation: stop if --skip-nonfinite skipped every gradient step of the period (period = [tried, taken]),
    since the run has diverged; else start the next period."""
    if period[0] and not period[1]:
        stop_diverged(f"--skip-nonfinite skipped all {period[0]} gradient steps (non-finite losses) of the evaluation "
                      "period ending", global_step, checkpoint)  # fmt: skip
    return [0, 0]


class Progress:
    """Progress lines at most every --progress-interval seconds; the run's ETA adds two measured rates, wall time per
    env step since `since` (from global step `step_base`) and per gradient step (train_s over grad_steps), since a
    gradient step costs as much as hundreds of env steps."""

    def __init__(self, args: Args, step_base: int = 0, since: float | None = None):
        self.args, self.interval, self.step_base, self.since = args, args.progress_interval, step_base, since or time.time()
        self.last, self.train_s, self.grad_steps = time.time(), 0.0, 0

    def due(self, force: bool = False) -> bool:
        if not force and time.time() - self.last < self.interval:
            return False
        self.last = time.time()
        return True

    def run_eta(self, global_step: int, next_train: float, grad_left: int = 0, phase_s: float = 0.0, phase_done: int = 0):
        """ETA of the run: the env steps left at their rate, plus the gradient steps left at theirs: those of the
        training phases still to come and `grad_left` more, the rest of a phase in progress, which has taken `phase_s`
        seconds for its first `phase_done` steps."""
        args = self.args
        phases = (args.total_timesteps - next_train) // args.train_every + 1 if next_train <= args.total_timesteps else 0
        grad_left += phases * args.train_steps
        train_s, grad_steps = self.train_s + phase_s, self.grad_steps + phase_done
        if global_step <= self.step_base or (grad_left and not grad_steps):
            return "?"  # no gradient step timed yet
        env_s = (time.time() - self.since - train_s) / (global_step - self.step_base)
        return hms(env_s * (args.total_timesteps - global_step) + (train_s / grad_steps if grad_steps else 0.0) * grad_left)


def hms(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def machine(device: torch.device) -> dict:
    """What picks the kernels, and with them the last bits of every float: a seed reproduces a run only where all match."""
    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo.splitlines() if line.startswith("flags")), [])
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    return {"cpu": cpu or "unknown", "isa": [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags],
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "gpu": gpu}  # fmt: skip


def eval_line(global_step: int, returns: list) -> str:
    """The line an evaluation prints, in training and with --eval-only alike."""
    mean, std = np.mean(returns), np.std(returns)
    return f"eval global_step={global_step}: return {mean:.1f} +- {std:.1f} over {len(returns)} episodes"


def eta(done: float, total: float, since: float) -> str:
    """the time left for `total` at the rate of `done` since `since` (a time.time()), as h:mm:ss"""
    return hms((total - done) * (time.time() - since) / done) if done > 0 else "?"


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    if args.eval_only:  # the model's shape comes from the checkpoint, not the command line
        ckpt = read_checkpoint(args.checkpoint, "--checkpoint", MODEL_KEYS)
        for k in SHAPING_ARGS:
            setattr(args, k, ckpt["args"][k])
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    resumed = None
    if args.resume:  # the whole training state of the episode boundary the checkpoint closed
        resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", STATE_KEYS)
        changed = [f"--{k.replace('_', '-')} {resumed['args'].get(k)} -> {getattr(args, k)}"  # None: an older script's
                   for k in (*SHAPING_ARGS, *RESUME_ARGS) if getattr(args, k) != resumed["args"].get(k)]  # fmt: skip
        if changed:
            fail("--resume with arguments that differ from the checkpoint's: " + "; ".join(changed))
    stop_on_signals(run_dir)  # already here: reading DAVIS's videos can take a minute
    # the videos and envs (their own seeded RNGs) and the memory check before the run dir: a bad path leaves nothing
    env, eval_env, n_train_videos, n_eval_videos = make_envs(args)
    action_dim = env.action_dim
    if not args.eval_only:
        check_memory(args, action_dim)
    make_run_dir(run_dir)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_dir.name, save_code=True)  # fmt: skip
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
    machine_info = machine(device)
    print("machine: " + ", ".join(f"{k} {' '.join(v) if isinstance(v, list) else v}" for k, v in machine_info.items()))
    if args.bf16 and device.type == "cpu" and not {"avx512_bf16", "amx_bf16"} & set(machine_info["isa"]):
        print("warning: this CPU has no bfloat16 matrix units (avx512_bf16, amx_bf16), so --bf16 is emulated and slower "
              "than fp32 (13x for cwm_plsm's training step on an AVX2 AMD EPYC)")  # fmt: skip

    wm = WorldModel(args, action_dim).to(device)
    actor = Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim).to(device)
    value = mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1).to(device)
    networks = {"world_model": wm, "actor": actor, "value": value}  # the keys they are saved under
    name = "RePo + PLSM" if args.plsm else "RePo"
    print(f"{name} on {args.env} ({args.background} backgrounds, {args.background_key} key: {n_train_videos} train "
          f"videos, eval on {n_eval_videos} {args.eval_backgrounds} ones), device {device}, run dir {run_dir}")  # fmt: skip

    global_step, start_time, eval_curve, skipped, last_eval = 0, time.time(), [], 0, (None, None)
    wall_before = resumed["train_time"] if resumed else 0.0  # a resumed run's summary covers the whole run
    video_dir = run_dir / "videos" if args.capture_video else None
    if args.eval_only:
        if ckpt.get("action_dim", action_dim) != action_dim:  # a checkpoint.pt's is its env's
            fail(f"--checkpoint {args.checkpoint}: has {ckpt['action_dim']} actions; {args.env} has {action_dim}")
        load_weights(networks, ckpt, "--checkpoint", args.checkpoint)
        if bad := first_nonfinite(networks):
            fail(f"--checkpoint {args.checkpoint}: holds non-finite parameters ({bad})")
        global_step = ckpt["global_step"]
        progress = Progress(args)
    else:
        model_opt = torch.optim.Adam(wm.parameters(), lr=args.model_lr)
        actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
        value_opt = torch.optim.Adam(value.parameters(), lr=args.value_lr)
        log_lagrange = torch.tensor(math.log(args.init_lagrange), device=device, requires_grad=True)
        lagrange_opt = torch.optim.Adam([log_lagrange], lr=args.lagrange_lr)
        optimizers = {"model": model_opt, "actor": actor_opt, "value": value_opt, "lagrange": lagrange_opt}
        buffer = SequenceBuffer(args.buffer_size, (3, 64, 64), action_dim)
        refill_until = 0  # a resume without the buffer trains again once it holds a full prefill's worth
        next_train, next_eval = args.learning_starts, args.eval_freq or math.inf
        next_ckpt = args.checkpoint_freq or math.inf
        episode, episode_return, period = 0, None, [0, 0]  # gradient steps tried / taken since the last evaluation
        if resumed:
            load_weights(networks, resumed, "--resume", run_dir / "checkpoint.pt")
            load_states(optimizers, resumed["optimizers"])
            with torch.no_grad():
                log_lagrange.copy_(resumed["log_lagrange"])
            if "buffer" in resumed:
                buffer.load_state_dict(resumed["buffer"])
            else:
                refill_until = resumed["global_step"] + args.learning_starts
            set_rng_state(resumed["rng"])
            env.set_rng_state(resumed["env_rng"])
            eval_env.set_rng_state(resumed["eval_env_rng"])
            global_step, next_train, next_eval = resumed["global_step"], resumed["next_train"], resumed["next_eval"]
            next_ckpt, eval_curve, skipped = resumed["next_ckpt"], resumed["eval_curve"], resumed["skipped"]
            episode, period = resumed["episode"], resumed.get("period", [0, 0])
            print(f"resumed from {run_dir / 'checkpoint.pt'} at global_step={global_step}")
        # the checkpoint a divergence falls back to: the one resumed from, then each one written
        step_base, done, checkpoint = global_step, True, run_dir / "checkpoint.pt" if resumed else None
        progress = Progress(args, step_base, start_time)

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
            sps = int((global_step - step_base) / (time.time() - start_time))
            if done:
                episode, episode_return = episode + 1, ret
                writer.add_scalar("charts/episodic_return", episode_return, global_step)
                writer.add_scalar("charts/episodic_length", episode_len, global_step)
                writer.add_scalar("charts/SPS", sps, global_step)
            if progress.due(force=global_step >= args.total_timesteps):  # the prefill and episodes take minutes
                last = f"{episode_return:.1f}" if episode_return is not None else "-"  # - until an episode ends
                prefill = (f" (prefill ETA {eta(global_step - step_base, args.learning_starts - step_base, start_time)})"
                           if global_step < args.learning_starts else "")  # fmt: skip
                print(f"global_step={global_step}{prefill} episode={episode} episodic_return={last} SPS={sps} "
                      f"run ETA {progress.run_eta(global_step, next_train)}", flush=True)  # fmt: skip

            # ALGO LOGIC: training
            if global_step >= next_train:
                next_train += args.train_every
                if global_step >= refill_until:
                    sums, count, phase_start = {}, 0, time.time()
                    for i in range(args.train_steps):
                        if i and progress.due():  # a gradient step takes seconds on a CPU: a phase, many minutes
                            phase_s = time.time() - phase_start
                            run = progress.run_eta(global_step, next_train, args.train_steps - i, phase_s, i)
                            print(f"  gradient step {i}/{args.train_steps} at global_step={global_step}, "
                                  f"{phase_s / i:.1f} s/step, phase ETA {eta(i, args.train_steps, phase_start)}, "
                                  f"run ETA {run}", flush=True)  # fmt: skip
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
                        logged = {**terms, "model_loss": model_loss, **behaviour, **stats, "lagrange_loss": lagrange_loss,
                                  "lagrange_multiplier": log_lagrange.detach().exp()}  # fmt: skip
                        sums = {k: v.detach() + sums.get(k, 0) for k, v in logged.items()}
                        count += 1
                    progress.train_s += time.time() - phase_start
                    progress.grad_steps += args.train_steps
                    period = [period[0] + args.train_steps, period[1] + count]
                    if count:
                        means = dict(zip(sums, (torch.stack(list(sums.values())) / count).tolist()))  # one sync per phase
                        if bad := ", ".join(k for k, v in means.items() if not math.isfinite(v)):  # the terms first
                            stop_diverged(f"non-finite {bad} in the training phase ending", global_step, checkpoint)
                        for k, v in means.items():
                            writer.add_scalar(f"stats/{k}" if k.endswith("_norm") else f"losses/{k}", v, global_step)
                    if bad := first_nonfinite(networks):  # e.g. a finite loss with an infinite gradient
                        stop_diverged(f"non-finite parameter {bad} after the training phase ending", global_step, checkpoint)

            if global_step >= next_eval:
                next_eval += args.eval_freq
                period = check_period(period, global_step, checkpoint)
                returns = evaluate(eval_env, wm, actor, args, device, video_dir, global_step, progress,
                                   lambda g=global_step, n=next_train: progress.run_eta(g, n))  # fmt: skip
                last_eval = (global_step, returns)
                eval_curve.append([global_step, float(np.mean(returns))])
                writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
                print(eval_line(global_step, returns), flush=True)

            if done and global_step >= next_ckpt and global_step < args.total_timesteps:  # at episode ends only
                next_ckpt = (global_step // args.checkpoint_freq + 1) * args.checkpoint_freq
                state = {"script": "repo_plsm.py", "args": asdict(args), "action_dim": action_dim,
                         **{k: net.state_dict() for k, net in networks.items()},
                         "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
                         "log_lagrange": log_lagrange.detach().cpu(), "rng": rng_state(), "env_rng": env.rng_state(),
                         "eval_env_rng": eval_env.rng_state(), "global_step": global_step, "next_train": next_train,
                         "next_eval": next_eval, "next_ckpt": next_ckpt, "eval_curve": eval_curve, "skipped": skipped,
                         "episode": episode, "period": period,
                         "train_time": wall_before + time.time() - start_time}  # fmt: skip
                if args.checkpoint_buffer:  # 10-34 s to write at 500k transitions
                    state["buffer"] = buffer.state_dict()
                    print(f"writing {run_dir / 'checkpoint.pt'} with the replay buffer's {len(buffer)} transitions "
                          f"({len(buffer) * OBS_BYTES / 2**30:.2f} GiB of observations), run ETA "
                          f"{progress.run_eta(global_step, next_train)}", flush=True)  # fmt: skip
                save_checkpoint(run_dir / "checkpoint.pt", state)
                checkpoint = run_dir / "checkpoint.pt"

        check_period(period, global_step, checkpoint)  # the steps since the last evaluation, before the final one
        if args.save_model:
            save_checkpoint(run_dir / "model.pt", {"script": "repo_plsm.py", "args": asdict(args), "action_dim": action_dim,
                                                   **{k: net.state_dict() for k, net in networks.items()},
                                                   "global_step": global_step})  # fmt: skip
            print(f"model saved to {run_dir / 'model.pt'}")
            load_states(networks, read_checkpoint(run_dir / "model.pt", "--save-model", MODEL_KEYS))  # evaluate what was saved
    train_time = time.time() - start_time

    if last_eval[0] == global_step:
        eval_returns = last_eval[1]  # the periodic evaluation at the last step is the final one
    else:
        eval_returns = evaluate(eval_env, wm, actor, args, device, video_dir, global_step, progress)
        eval_curve.append([global_step, float(np.mean(eval_returns))])
        writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
        print(eval_line(global_step, eval_returns), flush=True)
    summary = {
        "script": "repo_plsm.py", "env": args.env, "seed": args.seed, "plsm": args.plsm, "beta": args.beta,
        "global_step": global_step, "wall_time_s": wall_before + time.time() - start_time,
        "sps": 0.0 if args.eval_only else (global_step - (resumed["global_step"] if resumed else 0)) / train_time,
        "args": asdict(args), "machine": machine_info, "eval_return_mean": float(np.mean(eval_returns)),
        "eval_return_std": float(np.std(eval_returns)),
        "eval_returns": [float(x) for x in eval_returns], "eval_curve": eval_curve, "skipped_batches": skipped,
        "eval_truncated": 0,  # no step cap below the protocol's: every evaluation episode runs to --episode-length
        "background": args.background, "background_key": args.background_key, "eval_backgrounds": args.eval_backgrounds,
    }  # fmt: skip
    write_json(run_dir / "summary.json", summary)
    print(f"wrote {run_dir / 'summary.json'}")
    writer.close()
    if args.track:
        wandb.finish()
