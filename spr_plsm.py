# docs and experiment results can be found at docs/spr_plsm.md
"""SPR (Schwarzer et al. 2021) on Atari 100k, with Parsimonious Latent Space Model dynamics: Saanum, Dayan & Schulz
(2024), Sec. 3.3 and App. I.

PLSM:  z = f_o(s),  h = f(z, a),  z' = renorm(relu(z + d(h, a))),  loss = C51 + 5 * mean_k(2 - 2cos) + beta * ||h||^2
SPR:   z = f_o(s),  z' = renorm(relu(T(z, a))),                    loss = C51 + 5 * mean_k(2 - 2cos)  (--no-plsm)
Settings follow the reference code mila-iqia/spr (scripts/run.py, src/models.py, src/algos.py) with rlpyt's
'ernbw' config: data-efficient Rainbow (dueling noisy C51, double DQN, n-step 10, PER) plus the SPR loss.
"""

import copy
import difflib
import importlib.util
import json
import math
import os
import pickle
import random
import shlex
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch, the environments and their action spaces)"""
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
    capture_video: bool = False
    """whether to record the first episode of the final evaluation to {run_dir}/videos/eval.mp4"""
    run_dir: str | None = None
    """where outputs go; default runs/{env}__{exp_name}__{seed}__{unix_time}"""
    save_model: bool = False
    """whether to save the model to {run_dir}/model.pt at the end"""
    eval_only: bool = False
    """only evaluate the model in --checkpoint (no training)"""
    checkpoint: str | None = None
    """a model.pt (--save-model) or a run's checkpoint.pt to evaluate with --eval-only"""
    checkpoint_freq: int = 500
    """write the whole training state to {run_dir}/checkpoint.pt every N agent steps, atomically (0: never)"""
    checkpoint_buffer: bool = True
    """include the replay buffer in checkpoint.pt (without it a resumed run refills it and no longer matches)"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt (the same seed then gives the same numbers on CPU)"""
    skip_nonfinite: bool = False
    """skip an update whose loss is not finite (counted in charts/skipped_updates) instead of stopping the run"""
    log_freq: int = 100
    """log averaged losses to TensorBoard every N agent steps"""
    progress_interval: float = 10.0
    """seconds between progress lines (training, the random prefill, evaluation, checkpoint writes); 0 prints all"""

    # Algorithm specific arguments
    env: str = "Pong"
    """the Atari 100k game (any case; ALE/Pong-v5 too): Alien Amidar Assault Asterix BankHeist BattleZone
    Boxing Breakout ChopperCommand CrazyClimber DemonAttack Freeway Frostbite Gopher Hero Jamesbond Kangaroo
    Krull KungFuMaster MsPacman Pong PrivateEye Qbert RoadRunner Seaquest UpNDown"""
    plsm: bool = True  # PLSM: the flag
    """PLSM dynamics (query net + residual transition + beta*||h||^2); --no-plsm is the original SPR"""
    beta: float = 5.0  # PLSM: the weight of the penalty
    """weight of the PLSM term beta * mean(h^2) (not multiplied by the SPR weight)"""
    query_channels: int = 64  # PLSM: the size of the query
    """channels of the PLSM query h (C x 7 x 7)"""
    total_timesteps: int = 100_000
    """agent steps of training (4 frames each; Atari 100k = 400k frames)"""
    learning_starts: int = 2000
    """agent steps of uniformly random actions before the first update (rlpyt min_steps_learn)"""
    buffer_size: int = 1_000_000
    """replay capacity in agent steps (the reference's 1e6; only min(this, --total-timesteps) is allocated)"""
    batch_size: int = 32
    """the batch size of sample from the replay memory"""
    updates_per_step: int = 2
    """gradient updates per agent step (the reference's replay ratio 64 / batch 32)"""
    learning_rate: float = 1e-4
    """Adam learning rate"""
    adam_eps: float = 1.5e-4
    """Adam epsilon"""
    gamma: float = 0.99
    """the discount factor gamma"""
    n_step: int = 10
    """n-step return length"""
    n_step_done: Literal["reference", "any"] = "reference"
    """the done that ends the n-step bootstrap: SPR's runs' d_t (reference) or any(d_t..d_{t+n-1}) (docs: item 6)"""
    pri_alpha: float = 0.5
    """prioritized replay exponent alpha"""
    pri_beta0: float = 0.4
    """initial prioritized replay importance-sampling exponent, annealed linearly to 1"""
    pri_beta_steps: int = 100_000
    """agent step at which the importance-sampling exponent reaches 1"""
    n_atoms: int = 51
    """C51 atoms"""
    v_min: float = -10.0
    """the return lower bound of C51's support"""
    v_max: float = 10.0
    """the return upper bound of C51's support"""
    hidden_size: int = 256
    """hidden units of the dueling head's value and advantage streams"""
    noisy_std: float = 0.5
    """NoisyNet sigma_0 (the reference's fixed default, commit c80e56a)"""
    jumps: int = 5
    """K, the number of steps the transition model predicts"""
    spr_weight: float = 5.0
    """weight of the mean over K of the normalized-L2 loss (2 - 2cos); 5 equals the paper's lambda = 2 on -sum cos"""
    momentum_tau: float = 1.0
    """rlpyt copy weight of the SPR target encoder (1: hard copy every update, the augmented SPR; paper tau = 0)"""
    clip_grad_norm: float = 10.0
    """gradient norm clip, applied separately to the stem (encoder + head) and to the transition model"""
    eval_episodes: int = 100
    """episodes of the final evaluation"""
    eval_freq: int = 0
    """evaluate every N agent steps during training with --eval-freq-episodes episodes (0: only at the end)"""
    eval_freq_episodes: int = 10
    """episodes of each intermediate evaluation"""
    eval_envs: int = 25
    """evaluation environments run side by side (one episode each), batched through the network"""
    eval_max_steps: int = 27_000
    """agent steps at which an evaluation episode is cut (27k = 108k frames; below it the evaluation has no HNS)"""
    eval_epsilon: float = 0.001
    """epsilon of evaluation actions (noisy nets off)"""
    bf16: bool = False
    """autocast the update's convolutions and matmuls to bfloat16 (the rest, acting and evaluation stay fp32)"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/spr_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294967295]",  # numpy's seeds are < 2^32 (the eval envs' seed + 10000 + i goes to gymnasium: any size)
    "beta": "[0, inf)", "query_channels": "[1, inf)",  # PLSM: the penalty's weight and the query's size
    "n_atoms": "[2, inf)",  # C51's support needs two atoms for a spacing
    "pri_alpha": "[0, 1]",  # PER's range: 0 is uniform, 1 proportional to the priority
    "v_min": "(-inf, inf)", "v_max": "(-inf, inf)",  # v_min < v_max is a cross-field check
    "clip_grad_norm": "(0, inf)",  # 0 would zero every gradient: a run that never learns
    "checkpoint_freq": "[0, inf)", "log_freq": "[1, inf)", "progress_interval": "[0, inf)", "total_timesteps": "[1, inf)",
    "learning_starts": "[0, inf)", "buffer_size": "[1, inf)", "batch_size": "[1, inf)", "updates_per_step": "[1, inf)",
    "learning_rate": "(0, inf)", "adam_eps": "(0, inf)", "gamma": "(0, 1]", "n_step": "[1, inf)", "pri_beta0": "[0, 1]",
    "pri_beta_steps": "[1, inf)", "hidden_size": "[1, inf)", "noisy_std": "[0, inf)", "jumps": "[1, inf)",
    "spr_weight": "[0, inf)", "momentum_tau": "(0, 1]", "eval_episodes": "[1, inf)", "eval_freq": "[0, inf)",
    "eval_freq_episodes": "[1, inf)", "eval_envs": "[1, inf)", "eval_max_steps": "[1, inf)", "eval_epsilon": "[0, 1]",
}  # fmt: skip
# Random and human scores: mila-iqia/spr src/rlpyt_utils.py (Wang et al. 2016)
GAMES = {
    "Alien": (227.8, 7127.7), "Amidar": (5.8, 1719.5), "Assault": (222.4, 742.0), "Asterix": (210.0, 8503.3),
    "BankHeist": (14.2, 753.1), "BattleZone": (2360.0, 37187.5), "Boxing": (0.1, 12.1), "Breakout": (1.7, 30.5),
    "ChopperCommand": (811.0, 7387.8), "CrazyClimber": (10780.5, 35829.4), "DemonAttack": (152.1, 1971.0),
    "Freeway": (0.0, 29.6), "Frostbite": (65.2, 4334.7), "Gopher": (257.6, 2412.5), "Hero": (1027.0, 30826.4),
    "Jamesbond": (29.0, 302.8), "Kangaroo": (52.0, 3035.0), "Krull": (1598.0, 2665.5), "KungFuMaster": (258.5, 22736.3),
    "MsPacman": (307.3, 6951.6), "Pong": (-20.7, 14.6), "PrivateEye": (24.9, 69571.3), "Qbert": (163.9, 13455.0),
    "RoadRunner": (11.5, 7845.0), "Seaquest": (68.4, 42054.7), "UpNDown": (533.4, 11693.2),
}  # fmt: skip
# arguments a resumed run may change; any other difference is refused, since it would change the run
RESUME_MAY_CHANGE = (
    "exp_name cuda track wandb_project_name wandb_entity capture_video run_dir save_model eval_only checkpoint "
    "checkpoint_freq checkpoint_buffer resume skip_nonfinite log_freq progress_interval"
).split()
# what --eval-only reads from the command line; everything else (the model's shape and game) comes from the checkpoint
EVAL_FROM_CLI = RESUME_MAY_CHANGE + "seed torch_deterministic eval_episodes eval_envs eval_max_steps eval_epsilon bf16".split()
MODEL_KEYS = ("args", "model", "num_actions", "global_step")  # what --eval-only reads; checkpoint.pt holds them too
STATE_KEYS = ("args", "model", "target_q", "spr_target", "optimizer", "rng", "env", "global_step")  # what --resume reads
# the training loop's own state, saved in checkpoint.pt beside the environment's
LOOP_KEYS = ("stack", "lives", "life_pos", "ep_return", "ep_length", "last_return", "skipped", "updates", "sums", "count")
SCRIPT = Path(__file__).name
OLDER = f"not a checkpoint of this version of {SCRIPT} (made by another script or an older version)"
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # the stops that say how to resume
EPS = 1e-6
STEP_BYTES = 84 * 84 + 1 + 8 + 4 + 4 + 8  # one replay step: frame, pos, action, reward, done, priority


# ---------------------------------------------------------------- environment
def game_name(env: str) -> str | None:
    """The canonical game name for Pong, pong, ALE/Pong-v5, ...; None if it is not one of the 26."""
    key = env.removeprefix("ALE/").removesuffix("-v5").replace("_", "").lower()
    return next((g for g in GAMES if g.lower() == key), None)


def human_normalized_score(game: str, score: float) -> float:
    random_score, human_score = GAMES[game]
    return (score - random_score) / (human_score - random_score)


def make_env(game: str, render: bool = False) -> gym.Env:
    """ALE v5 without sticky actions, 4-frame skip with a 2-frame max-pool, 84x84 grayscale, up to 30 no-ops.
    Life loss and reward clipping are applied by the training loop, so evaluation sees full games and raw scores."""
    gym.register_envs(ale_py)
    mode = "rgb_array" if render else None
    env = gym.make(f"ALE/{game}-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=False, render_mode=mode)
    return gym.wrappers.AtariPreprocessing(
        env, noop_max=30, frame_skip=4, screen_size=84, terminal_on_life_loss=False, grayscale_obs=True, scale_obs=False
    )


def env_state(env: gym.Env) -> dict:
    """Everything that decides the environment's future: ALE state with its RNG, lives, and the numpy generators."""
    u, ale = env.unwrapped, env.unwrapped.ale.cloneState(include_rng=True)
    rngs = {"np_random": u.np_random.bit_generator.state, "action_space": env.action_space.np_random.bit_generator.state}
    return {"ale": ale, "lives": env.lives, "game_over": env.game_over, **rngs}


def set_env_state(env: gym.Env, state: dict) -> None:
    u = env.unwrapped
    u.ale.restoreState(state["ale"])
    env.lives, env.game_over = state["lives"], state["game_over"]
    u.np_random.bit_generator.state = state["np_random"]
    env.action_space.np_random.bit_generator.state = state["action_space"]


def push_frame(stack: np.ndarray, frame: np.ndarray | None) -> np.ndarray:
    """The 4-frame stack, oldest first; None starts a new stack of zeros (a reset, or a life loss as in rlpyt)."""
    return np.zeros_like(stack) if frame is None else np.concatenate([stack[1:], frame[None]])


# ---------------------------------------------------------------- replay
class ReplayBuffer:
    """Prioritized replay of single frames (rlpyt's frame buffer): obs_t is rebuilt from frames t-3..t, zeroed before
    the start of its life. Stores a_t, sign-clipped r_t, and d_t (life loss, game over or time limit) per step."""

    ARRAYS = ("frames", "pos", "actions", "rewards", "dones", "priorities")

    def __init__(self, capacity: int, alpha: float):
        self.capacity, self.alpha = capacity, alpha
        self.frames = np.zeros((capacity, 84, 84), dtype=np.uint8)
        self.pos = np.zeros(capacity, dtype=np.int8)  # steps since the life started, capped at 3
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.priorities = np.zeros(capacity, dtype=np.float64)  # p^alpha
        self.cursor, self.size = 0, 0

    def add(self, frame, pos, action, reward, done) -> None:
        i = self.cursor
        self.frames[i], self.pos[i], self.actions[i], self.rewards[i], self.dones[i] = frame, min(pos, 3), action, reward, done
        self.priorities[i] = 1.0  # rlpyt's default priority 1 (1^alpha) for new samples
        self.cursor, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def valid_mask(self, n_step: int, jumps: int) -> np.ndarray:
        """The indices rlpyt's sum tree can sample (sum_tree.py AsyncSumTree.advance): not the 3 oldest steps
        (off_forward 3: ring slots 0..2 until it wraps), nor the 1 + n + (K + 1) newest (off_backward)."""
        logical = (np.arange(self.capacity) - (self.cursor - self.size)) % self.capacity
        return (logical >= 3) & (logical < self.size - (n_step + jumps + 2))

    def stacks(self, idx: np.ndarray) -> np.ndarray:
        back = np.arange(3, -1, -1)
        frames = self.frames[(idx[..., None] - back) % self.capacity]
        return frames * (back <= self.pos[idx][..., None])[..., None, None]

    def sample(self, batch_size: int, beta: float, n_step: int, jumps: int, gamma: float, n_step_done: str = "reference"):
        """A PER batch of indices t (proportional to p^alpha) with normalized IS weights, built by batch()."""
        p = np.where(self.valid_mask(n_step, jumps), self.priorities, 0.0)
        cum = np.cumsum(p)
        idx = np.minimum(np.searchsorted(cum, np.random.random(batch_size) * cum[-1], side="right"), self.capacity - 1)
        weights = (1.0 / (p[idx] + 1e-5)) ** beta  # the 1e-5 of SPR's sample_batch
        return {**self.batch(idx, n_step, jumps, gamma, n_step_done), "weights": weights / weights.max()}

    def batch(self, idx: np.ndarray, n_step: int, jumps: int, gamma: float, n_step_done: str = "reference") -> dict:
        """obs_t..t+K, a_t..t+K, d_t..t+K, the n-step return (cut after the first done, its reward kept), done_n and the
        bootstrap obs: 'reference' d_t and s_{t+min(j, n)} for a first done at t+j, j <= K (sanitize_batch), else s_{t+n};
        'any' any(d_t..d_{t+n-1}) and s_{t+n} (docs/spr_plsm.md, item 6)."""
        steps = (idx[:, None] + np.arange(max(n_step, jumps + 1))) % self.capacity
        r, d = self.rewards[steps[:, :n_step]], self.dones[steps[:, :n_step]]
        alive = np.cumprod(np.concatenate([np.ones((len(idx), 1)), 1 - d[:, :-1]], 1), 1)  # no done before t+j
        dones = self.dones[steps[:, : jumps + 1]]
        if n_step_done == "any":
            done_n, boot = 1 - alive[:, -1] * (1 - d[:, -1]), np.full(len(idx), n_step)
        else:  # sanitize_batch looks for the first done in d_t..d_{t+K}; it overwrites obs j+1.., so s_{t+n} if j >= n
            done_n, boot = d[:, 0], np.where(dones.any(1), np.minimum(dones.argmax(1), n_step), n_step)
        obs, next_obs = self.stacks(steps[:, : jumps + 1]), self.stacks((idx + boot) % self.capacity)
        returns = (alive * gamma ** np.arange(n_step) * r).sum(1)
        actions = self.actions[steps[:, : jumps + 1]]
        return dict(idx=idx, obs=obs, next_obs=next_obs, actions=actions, dones=dones, returns=returns, done_n=done_n)

    def update_priorities(self, idx: np.ndarray, priorities: np.ndarray) -> None:
        idx, first = np.unique(idx, return_index=True)  # an index drawn twice keeps its first priority, as rlpyt's
        self.priorities[idx] = priorities[first] ** self.alpha  # update_batch_priorities (np.unique return_index)

    def state_dict(self) -> dict:
        arrays = {k: torch.from_numpy(getattr(self, k)[: self.size].copy()) for k in self.ARRAYS}
        return {**arrays, "cursor": self.cursor, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        for k in self.ARRAYS:
            getattr(self, k)[: state["size"]] = state[k].numpy()
        self.cursor, self.size = state["cursor"], state["size"]


# ---------------------------------------------------------------- networks
def renormalize(x: torch.Tensor) -> torch.Tensor:
    """Min-max scale each sample over C x H x W to [0, 1] (models.py renormalize)."""
    flat = x.flatten(1)
    lo, hi = flat.min(1, keepdim=True).values, flat.max(1, keepdim=True).values
    return ((flat - lo) / (hi - lo)).view_as(x)


def augment(x: torch.Tensor) -> torch.Tensor:
    """Random shift (replicate-pad 4, random 84x84 crop: one gather from the uint8 frames) then intensity x * (1 + 0.05
    clip(N(0,1), -2, 2)), one draw per image (models.py shift + Intensity); in bfloat16 under --bf16, as the convs take it."""
    n, c, h, w = x.shape
    kind = x.device.type
    dtype = torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else torch.float32
    shift = torch.randint(0, 9, (n, 2)).to(x.device) - 4  # kornia RandomCrop((84, 84)) of the padded image: offsets 0..8
    rows = (shift[:, :1] + torch.arange(h, device=x.device)).clamp(0, h - 1)
    cols = (shift[:, 1:] + torch.arange(w, device=x.device)).clamp(0, w - 1)
    index = (rows[:, :, None] * w + cols[:, None, :]).view(n, 1, h * w).expand(n, c, h * w)
    crop = x.flatten(2).gather(2, index).view(n, c, h, w)
    scale = (1.0 + 0.05 * torch.randn(n, 1, 1, 1, device=x.device).clamp(-2.0, 2.0)) / 255.0
    return crop.to(dtype).mul_(scale.to(dtype))


def q_values(logits: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """E[Z] per action, elementwise: under --bf16 autocast would run a `@ support` matmul in bfloat16"""
    return (F.softmax(logits, -1) * support).sum(-1)


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    return x * scale + x.detach() * (1 - scale)


class NoisyLinear(nn.Module):
    """Factorized Gaussian NoisyNet layer (models.py NoisyLinear); noise is resampled by reset_noise() alone."""

    def __init__(self, in_features: int, out_features: int, std_init: float):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        bound = 1 / math.sqrt(in_features)
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((out_features, in_features), std_init / math.sqrt(in_features)))
        self.bias_mu = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        self.bias_sigma = nn.Parameter(torch.full((out_features,), std_init / math.sqrt(out_features)))
        self.register_buffer("weight_epsilon", torch.zeros(out_features, in_features))
        self.register_buffer("bias_epsilon", torch.zeros(out_features))
        self.reset_noise()

    @staticmethod
    def _scale_noise(size: int) -> torch.Tensor:
        x = torch.randn(size)  # on the CPU generator, as the reference
        return x.sign() * x.abs().sqrt()

    @torch.no_grad()
    def reset_noise(self) -> None:
        eps_in, eps_out = self._scale_noise(self.in_features), self._scale_noise(self.out_features)
        self.weight_epsilon.copy_(torch.outer(eps_out, eps_in))
        self.bias_epsilon.copy_(eps_out)

    def forward(self, x: torch.Tensor, noise: bool = True) -> torch.Tensor:
        if not noise:
            return F.linear(x, self.weight_mu, self.bias_mu)
        weight = torch.addcmul(self.weight_mu, self.weight_sigma, self.weight_epsilon)  # mu + sigma * eps in one pass
        return F.linear(x, weight, torch.addcmul(self.bias_mu, self.bias_sigma, self.bias_epsilon))


class DuelingC51Head(nn.Module):
    """Dueling distributional head of noisy layers, gradient scaled by 2^-1/2 at its input (models.py
    DQNDistributionalDuelingHeadModel). project() is SPR's q_l1 projection: the first value and advantage layers."""

    def __init__(self, in_features: int, num_actions: int, n_atoms: int, hidden: int, std: float):
        super().__init__()
        self.num_actions, self.n_atoms = num_actions, n_atoms
        self.value_hidden, self.value_out = NoisyLinear(in_features, hidden, std), NoisyLinear(hidden, n_atoms, std)
        self.adv_hidden, self.adv_out = NoisyLinear(in_features, hidden, std), NoisyLinear(hidden, num_actions * n_atoms, std)
        self.noisy = [self.value_hidden, self.value_out, self.adv_hidden, self.adv_out]

    def reset_noise(self) -> None:
        for layer in self.noisy:
            layer.reset_noise()

    def forward(self, z: torch.Tensor, noise: bool = True) -> torch.Tensor:
        x = scale_grad(z.flatten(1), 2**-0.5)
        value = self.value_out(F.relu(self.value_hidden(x, noise)), noise).view(-1, 1, self.n_atoms).to(z.dtype)
        adv = self.adv_out(F.relu(self.adv_hidden(x, noise)), noise).view(-1, self.num_actions, self.n_atoms).to(z.dtype)
        return value + adv - adv.mean(1, keepdim=True)  # logits [B, A, atoms], in z's dtype: the dueling mean in fp32

    def project(self, z: torch.Tensor) -> torch.Tensor:
        x = z.flatten(1)  # QL1Head: noise off, no ReLU, no gradient scaling
        return torch.cat([self.value_hidden(x, noise=False), self.adv_hidden(x, noise=False)], -1).to(z.dtype)


class QNetwork(nn.Module):
    """Nature CNN (32/64/64, 8/4/3, strides 4/2/1) with renormalized 64x7x7 output, then the dueling C51 head."""

    def __init__(self, num_actions: int, args: Args):
        super().__init__()
        convs = (nn.Conv2d(4, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(), nn.Conv2d(64, 64, 3, 1), nn.ReLU())
        self.encoder = nn.Sequential(*convs)
        self.head = DuelingC51Head(64 * 7 * 7, num_actions, args.n_atoms, args.hidden_size, args.noisy_std)

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        # every network output in the master weights' dtype (a no-op without --bf16; --bf16's images are bfloat16)
        return renormalize(self.encoder(x).to(self.encoder[0].weight.dtype))

    def forward(self, x: torch.Tensor, noise: bool = True) -> torch.Tensor:
        return self.head(self.latent(x), noise)


def conv_block(inp: int, out: int, hidden: int = 64) -> nn.Sequential:
    """Conv3x3 -> ReLU -> BatchNorm -> Conv3x3, the reference TransitionModel with 0 residual blocks."""
    conv = lambda i, o: nn.Conv2d(i, o, 3, padding=1)
    return nn.Sequential(conv(inp, hidden), nn.ReLU(), nn.BatchNorm2d(hidden), conv(hidden, out))


class TransitionModel(nn.Module):
    """SPR: z' = renorm(relu(T([z, onehot(a)]))), non-residual (--residual-tm 0), a's one-hot broadcast over 7x7."""

    def __init__(self, num_actions: int, plsm: bool, query_channels: int, channels: int = 64):  # PLSM: its arguments
        super().__init__()
        self.num_actions, self.plsm = num_actions, plsm  # PLSM: which transition
        self.query = conv_block(channels + num_actions, query_channels) if plsm else None  # PLSM: h = f(z, a)
        self.network = conv_block((query_channels if plsm else channels) + num_actions, channels)  # PLSM: d(h, a)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        onehot = F.one_hot(a, self.num_actions).to(z.dtype)[:, :, None, None].expand(-1, -1, *z.shape[-2:])
        if not self.plsm:  # PLSM: the branch; below it, SPR's own transition
            return renormalize(F.relu(self.network(torch.cat([z, onehot], 1)).to(z.dtype))), None
        h = self.query(torch.cat([z, onehot], 1)).to(z.dtype)  # PLSM: the query
        delta = self.network(torch.cat([h, onehot], 1)).to(z.dtype)  # PLSM: the change depends on z only through h
        return renormalize(F.relu(z + delta)), h  # PLSM: residual z' = z + d(h, a), then SPR's ReLU + renormalize


class SPRModel(nn.Module):
    def __init__(self, num_actions: int, args: Args):
        super().__init__()
        self.qnet = QNetwork(num_actions, args)
        self.transition = TransitionModel(num_actions, args.plsm, args.query_channels)  # PLSM: its transition
        self.predictor = nn.Linear(2 * args.hidden_size, 2 * args.hidden_size)  # --final-classifier linear


def training_bytes(args: Args) -> tuple[int, int]:
    """Bytes of the training state (weights, gradients, Adam's two moments and the 2 target nets) at 18 actions, the most
    a game has, and of the replay buffer; built on the meta device: nothing is allocated and no RNG draws."""
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        model = SPRModel(18, args)
    weights = sum(p.numel() for p in model.parameters())
    targets = 2 * sum(t.numel() for t in model.qnet.state_dict().values())
    return 4 * (4 * weights + targets), min(args.buffer_size, args.total_timesteps) * STEP_BYTES


def check_memory(args: Args) -> None:
    """Stop in one line if the replay buffer and the model's training state (training_bytes) exceed the memory."""
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    model_bytes, buffer_bytes = training_bytes(args)
    if not args.eval_only and model_bytes + buffer_bytes > memory:
        parts = f"the replay buffer of {min(args.buffer_size, args.total_timesteps)} steps {buffer_bytes / 2**30:.1f}"
        parts += f", the model with Adam and its targets {model_bytes / 2**30:.1f}"
        fail(
            f"training needs about {(model_bytes + buffer_bytes) / 2**30:.1f} GiB ({parts}), more than this machine's "
            f"{memory / 2**30:.1f} GiB; lower --buffer-size (or --hidden-size, --query-channels)"
        )


# ---------------------------------------------------------------- losses and the update
def project_distribution(next_p, returns, done_n, gamma_n: float, support: torch.Tensor) -> torch.Tensor:
    """C51 projection of r^(n) + gamma^n z onto the support (algos.py dist_rl_loss): [B, P'] -> [B, P]."""
    delta_z = (support[-1] - support[0]) / (len(support) - 1)
    next_z = (returns[:, None] + gamma_n * (1 - done_n)[:, None] * support[None]).clamp(support[0], support[-1])
    coeffs = (1 - (next_z[:, None, :] - support[None, :, None]).abs() / delta_z).clamp(0, 1)  # [B, P, P']
    return (coeffs * next_p[:, None, :]).sum(-1)


def spr_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Normalized L2 = 2 - 2cos per prediction (models.py spr_loss, eps 1e-3)."""
    return (F.normalize(pred, dim=-1, eps=1e-3) - F.normalize(target, dim=-1, eps=1e-3)).pow(2).sum(-1)


def rollout(transition: TransitionModel, z: torch.Tensor, actions: torch.Tensor):
    """K predicted latents z_{t+1..t+K} from z_t and a_t..a_{t+K-1}: [B, K, C, 7, 7], and the queries h (PLSM)."""
    latents, queries = [], []
    for j in range(actions.shape[1]):
        z, h = transition(z, actions[:, j])  # PLSM: h, the query (None in SPR)
        latents.append(z)
        queries.append(h)  # PLSM: keep the queries for beta * ||h||^2
    return torch.stack(latents, 1), None if queries[0] is None else torch.stack(queries, 1)  # PLSM: h


def compute_losses(model: SPRModel, target_q: QNetwork, spr_target: QNetwork, batch: dict, args: Args, support):
    """One update's loss terms (algos.py loss): C51 cross-entropy, SPR and the PLSM term, each weighted and averaged
    with the PER importance weights; also the KL priorities, latent norms and the unweighted SPR loss per step."""
    B, K = batch["obs"].shape[0], args.jumps
    b = torch.arange(B, device=support.device)
    # one augmentation call: online obs_t, obs_{t+n} for the double-DQN online and target passes, obs_{t+1..t+K}
    x = augment(torch.cat([batch["obs"][:, 0], batch["next_obs"], batch["next_obs"], batch["obs"][:, 1:].flatten(0, 1)]))
    x0, x_next_online, x_next_target, x_future = x[:B], x[B : 2 * B], x[2 * B : 3 * B], x[3 * B :]
    z0 = model.qnet.latent(x0)
    log_p = F.log_softmax(model.qnet.head(z0), -1)[b, batch["actions"][:, 0]]
    with torch.no_grad():
        next_a = q_values(model.qnet(x_next_online), support).argmax(-1)
        next_p = F.softmax(target_q(x_next_target), -1)[b, next_a]
        target_p = project_distribution(next_p, batch["returns"], batch["done_n"], args.gamma**args.n_step, support)
        target_latents = spr_target.latent(x_future)  # one target-encoder pass over all K frames
        targets = spr_target.head.project(target_latents).view(B, K, -1)
    ce = -(target_p * log_p).sum(-1)
    tp = target_p.clamp(EPS, 1)
    kl = (tp * (tp.log() - log_p.detach())).sum(-1).clamp(EPS, 1 / EPS)

    latents, h = rollout(model.transition, z0, batch["actions"][:, :K])  # PLSM: h, the queries
    preds = model.predictor(model.qnet.head.project(latents.flatten(0, 1))).to(latents.dtype).view(B, K, -1)
    nonterminal = 1 - torch.sign(torch.cumsum(batch["dones"], 1))[:, 1 : K + 1]  # cut at the first done (life loss)
    spr_k = spr_loss(preds, targets) * nonterminal  # [B, K]
    w = batch["weights"]
    terms = {"td": (ce * w).mean(), "spr": args.spr_weight * (spr_k.mean(1) * w).mean()}
    if h is not None:  # PLSM: beta * mean over C x 7 x 7, over K (masked as SPR) and over the batch (IS-weighted)
        terms["plsm_reg"] = args.beta * ((h.pow(2).mean((2, 3, 4)) * nonterminal).mean(1) * w).mean()  # PLSM: the term
    stats = {"z_norm": z0.detach().flatten(1).norm(dim=1).mean()}
    if h is not None:  # PLSM: log the query's norm
        stats["h_norm"] = h.detach().flatten(2).norm(dim=-1).mean()  # PLSM: how much the query still carries
    per_step = {f"spr_step{k + 1}": v for k, v in enumerate(spr_k.detach().mean(0))}
    return terms, stats, per_step, kl


def copy_into(targets: list, sources: list, tau: float) -> None:
    """rlpyt update_state_dict: tau 1 is a hard copy, else target = tau * online + (1 - tau) * target."""
    with torch.no_grad():
        if tau == 1:
            torch._foreach_copy_(targets, sources)
        else:
            torch._foreach_lerp_(targets, sources, tau)


def target_pairs(model: SPRModel, target_q: QNetwork, spr_target: QNetwork) -> tuple:
    """(targets, sources) tensor lists: the whole Q network (noise buffers included) and, for the SPR target, the
    encoder and the two projection layers' means (the projection runs without noise)."""
    online = model.qnet.state_dict()
    q_pairs = (list(target_q.state_dict().values()), list(online.values()))
    names = [k for k in online if k.startswith("encoder.") or k.endswith(("hidden.weight_mu", "hidden.bias_mu"))]
    return q_pairs, ([spr_target.state_dict()[k] for k in names], [online[k] for k in names])


def make_learner(model: SPRModel) -> dict:
    """The Q target and the SPR target, copies of the online Q network without gradients, and their copy pairs."""
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    for p in (*target_q.parameters(), *spr_target.parameters()):
        p.requires_grad_(False)
    q_pairs, spr_pairs = target_pairs(model, target_q, spr_target)
    return {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}


def autocast(args: Args, device: torch.device) -> torch.autocast:
    """--bf16: the convolutions and matmuls in bfloat16 under autocast; the networks' outputs come back in fp32 (their
    forward passes cast them), so every loss, target and priority is computed in fp32."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


def update(model: SPRModel, learner: dict, optimizer, np_batch: dict, args: Args, support, device):
    """One gradient update (algos.py optimize_agent): new head noise, losses, one host transfer of the priorities and
    the logged values, the SPR target copy (before the step, as do_spr_loss), clipped Adam step, Q target copy.
    Returns (KL priorities, logged values), or (None, values) without touching anything if a value is not finite."""
    batch = {k: torch.from_numpy(v).to(device) for k, v in np_batch.items() if k != "idx"}
    for k in ("returns", "done_n", "dones", "weights"):
        batch[k] = batch[k].float()
    model.qnet.head.reset_noise()
    with autocast(args, device):
        terms, stats, per_step, kl = compute_losses(model, learner["target_q"], learner["spr_target"], batch, args, support)
    loss = sum(terms.values())
    logged = {"total": loss, **terms, **stats, **per_step}
    host = torch.cat([kl, torch.stack(list(logged.values())).detach()]).cpu().numpy()  # one transfer per update
    values = dict(zip(logged, host[len(kl) :].tolist()))
    if not np.isfinite(host).all():  # name the loss terms first, then the priorities, then the stats
        return None, {**{k: values[k] for k in terms}, "td_priority": float(host[: len(kl)].sum()), **values}
    copy_into(*learner["spr_pairs"], args.momentum_tau)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.qnet.parameters(), args.clip_grad_norm)  # the stem: encoder + head
    nn.utils.clip_grad_norm_(model.transition.parameters(), args.clip_grad_norm)  # the dynamics, separately
    optimizer.step()
    copy_into(*learner["q_pairs"], 1.0)  # target network copied every update, noise buffers included
    return host[: len(kl)], values


# ---------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(qnet: QNetwork, game: str, args: Args, episodes: int, support, device, video=None, progress=None, run_left=None):
    """Full games, raw scores, noise off, epsilon 0.001, one episode per env seeded by its index (not by the training
    RNGs); returns the scores and how many were cut at --eval-max-steps. run_left: the run's ETA (None: this is the rest)."""
    returns, cut, began, batches = [], 0, time.time(), -(-episodes // args.eval_envs)
    for start in range(0, episodes, args.eval_envs):
        n = min(args.eval_envs, episodes - start)
        envs = [make_env(game, render=video is not None and start + i == 0) for i in range(n)]
        rngs = [np.random.default_rng([args.seed, 7, start + i]) for i in range(n)]
        first = [e.reset(seed=args.seed + 10_000 + start + i)[0] for i, e in enumerate(envs)]
        stacks = [push_frame(np.zeros((4, 84, 84), np.uint8), f) for f in first]
        score, alive, frames = np.zeros(n), np.ones(n, bool), []
        for t in range(args.eval_max_steps):
            if progress is not None and progress.due():  # an evaluation is a long phase too
                left = eta(start // args.eval_envs * args.eval_max_steps + t, batches * args.eval_max_steps, began)
                where = f"episodes {start + 1}-{start + n}/{episodes}, step {t}/{args.eval_max_steps}, {alive.sum()} playing"
                print(f"  eval {where}, eval ETA at most {left}, run ETA {run_left or 'at most ' + left}", flush=True)
            active = np.flatnonzero(alive)
            obs = torch.from_numpy(np.stack([stacks[i] for i in active])).to(device).float() / 255.0
            greedy = q_values(qnet(obs, noise=False), support).argmax(-1).cpu().numpy()
            for i, a in zip(active, greedy):
                if rngs[i].random() < args.eval_epsilon:
                    a = rngs[i].integers(envs[i].action_space.n)
                frame, r, term, trunc, _ = envs[i].step(int(a))
                stacks[i], score[i] = push_frame(stacks[i], frame), score[i] + r
                if video is not None and start + i == 0:
                    frames.append(envs[i].render())
                alive[i] = not (term or trunc)
            if not alive.any():
                break
        if frames:
            import cv2

            video.parent.mkdir(parents=True, exist_ok=True)
            out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 15, frames[0].shape[1::-1])
            for f in frames:
                out.write(f[..., ::-1])
            out.release()
        for e in envs:
            e.close()
        returns.extend(score.tolist())
        cut += int(alive.sum())  # still playing at --eval-max-steps
    return returns, cut


def eval_line(global_step: int, returns: list, cut: int, args: Args) -> str:
    """The printed evaluation, marked when episodes were cut short: `eval global_step=N: return M +- SD over E episodes`"""
    n, mark = len(returns), f" ({cut} of {len(returns)} episodes cut at --eval-max-steps {args.eval_max_steps})" if cut else ""
    return f"eval global_step={global_step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {n} episodes{mark}"


def eval_checkpoint(args: Args) -> tuple[dict, SPRModel]:
    """--eval-only: the model in --checkpoint, with every argument but EVAL_FROM_CLI (so its shape and game) from it."""
    path, ckpt = args.checkpoint, read_checkpoint(args.checkpoint, "--checkpoint", MODEL_KEYS)
    for k in set(ckpt["args"]) - set(EVAL_FROM_CLI):
        setattr(args, k, ckpt["args"][k])
    if problems := out_of_bounds(args) + ([] if game_name(args.env) else [f"--env {args.env} is not a game here"]):
        fail(f"--checkpoint {path}: holds arguments that no run of {SCRIPT} accepts: {'; '.join(problems)}")
    env = make_env(game_name(args.env))
    num_actions = int(env.action_space.n)
    env.close()
    if ckpt["num_actions"] != num_actions:
        fail(f"--checkpoint {path}: has {ckpt['num_actions']} actions, {game_name(args.env)} {num_actions}")
    model = SPRModel(num_actions, args)
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError, AttributeError) as err:  # missing, extra or reshaped tensors
        fail(f"--checkpoint {path}: its weights do not fit the model its args describe ({type(err).__name__})")
    if first_nonfinite({"model": model}):
        fail(f"--checkpoint {path}: holds non-finite weights")
    return ckpt, model


# ----------------------------------------------------------------------------------------------------------------------
# Run plumbing: argument checks, checkpoints and resume, RNG state, progress, the machine record, outputs
# ----------------------------------------------------------------------------------------------------------------------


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
    """Stop with one clear line on bad input, before any work is done (and before the run dir is created)."""
    if problems := out_of_bounds(args):  # the checks below assume every value is in range
        fail("; ".join(problems))
    if not args.eval_only and game_name(args.env) is None:
        keys = {g.lower(): g for g in GAMES}
        close = difflib.get_close_matches(args.env.lower().replace("_", ""), keys, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(keys[k] for k in close)}?" if close else ""
        every = f"every choice: python {SCRIPT} --help, docs/spr_plsm.md#usage"
        problems.append(f"--env {args.env} is not an Atari 100k game{hint} ({every})")
    if not args.v_min < args.v_max or not math.isfinite(args.v_max - args.v_min):
        problems.append(f"C51 needs --v-min < --v-max, a finite span apart, got {args.v_min}, {args.v_max}")
    least, capacity = args.n_step + args.jumps + 6, min(args.buffer_size, args.total_timesteps)
    need, why = max(least, args.learning_starts), "--n-step + --jumps + 6, the replay's first sampleable step"
    if args.learning_starts >= least:
        why = f"the replay must hold the --learning-starts {args.learning_starts} steps before the first update"
        why += f"; or --learning-starts at most {capacity}" if capacity >= least else ""
    for name in ("total_timesteps", "buffer_size"):  # the first update needs its data
        if getattr(args, name) < need and not args.eval_only:
            problems.append(f"--{name.replace('_', '-')} must be at least {need} ({why}), got {getattr(args, name)}")
    if args.resume and (args.run_dir is None or not os.path.isfile(Path(args.run_dir, "checkpoint.pt"))):
        problems.append(f"--resume needs --run-dir holding a checkpoint.pt (none in {args.run_dir})")
    if not (args.resume or args.eval_only) and args.run_dir and os.path.isfile(Path(args.run_dir, "checkpoint.pt")):
        problems.append(f"--run-dir {args.run_dir} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir")
    if args.eval_only and args.checkpoint is None:
        problems.append("--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt")
    if args.checkpoint is not None and not args.eval_only:
        problems.append("--checkpoint is read only with --eval-only (to continue a run: --resume --run-dir RUN)")
    if args.track and importlib.util.find_spec("wandb") is None:
        problems.append("--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')")
    if problems:
        fail("; ".join(problems))
    check_memory(args)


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


def rng_state() -> dict:
    """Every global RNG the run draws from, in types that torch.load(weights_only=True) accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    numpy = [kind, torch.from_numpy(keys.copy()), pos, has_gauss, cached]
    cuda = {"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {}
    return {"python": random.getstate(), "numpy": numpy, "torch": torch.get_rng_state(), **cuda}


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy(), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def training_state(args, parts: dict, env, loop: tuple, global_step: int, eval_curve: list, train_time: float) -> dict:
    """What checkpoint.pt holds: each part's state_dict() (the buffer only with --checkpoint-buffer), the RNGs, and the
    env's and the loop's state (LOOP_KEYS), pickled into a byte tensor: ALE's state is no tensor."""
    blob = torch.frombuffer(bytearray(pickle.dumps({"env": env_state(env), **dict(zip(LOOP_KEYS, loop))})), dtype=torch.uint8)
    state = dict(args=asdict(args), rng=rng_state(), env=blob, num_actions=parts["model"].qnet.head.num_actions)
    state |= dict(global_step=global_step, eval_curve=eval_curve, train_time=train_time)
    return state | {k: p.state_dict() for k, p in parts.items() if k != "buffer" or args.checkpoint_buffer}


def restore(ckpt: dict, parts: dict, env) -> tuple:
    """Load a training_state() into the run's parts, RNGs and env; returns the loop's state (LOOP_KEYS) and counters."""
    for k in parts.keys() & ckpt.keys():  # the buffer only with --checkpoint-buffer
        parts[k].load_state_dict(ckpt[k])
    set_rng_state(ckpt["rng"])
    loop = pickle.loads(ckpt["env"].numpy().tobytes())
    set_env_state(env, loop["env"])
    return tuple(loop[k] for k in LOOP_KEYS), (ckpt["global_step"], ckpt["train_time"], ckpt["eval_curve"])


def first_nonfinite(modules: dict) -> str | None:
    """the name of the first parameter with a NaN or an inf (e.g. "model.encoder.0.weight"), or None"""
    return next((f"{m}.{n}" for m, mod in modules.items() for n, p in mod.named_parameters() if not p.isfinite().all()), None)


def stop_nonfinite(what: str, update: int, global_step: int, run_dir: Path):
    kept = "checkpoint.pt holds the last good state" if (run_dir / "checkpoint.pt").is_file() else "no checkpoint was written"
    fail(f"non-finite {what} at update {update} (global_step={global_step}); {kept}")


class ProgressFile:
    """The file torch.save writes to, in 16 MiB pieces with a progress line when one is due (the buffer makes it large)."""

    def __init__(self, file, name: str, total: int, progress, run_left: str):
        self.file, self.name, self.total, self.progress, self.run_left = file, name, total, progress, run_left
        self.written, self.began = 0, time.time()

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        for i in range(0, len(view), 2**24):
            before, self.written = self.written, self.written + self.file.write(view[i : i + 2**24])
            if self.written // 2**24 > before // 2**24 and self.progress.due():  # at most one line per 16 MiB
                line = f"  writing {self.name}: {self.written / 2**20:.0f} of about {self.total / 2**20:.0f} MiB"
                print(f"{line}, ETA {eta(self.written, self.total, self.began)}, run ETA {self.run_left}", flush=True)
        return len(view)

    def flush(self) -> None:  # torch.save's zip writer calls it
        self.file.flush()


def tensor_bytes(obj) -> int:
    obj = list(obj.values()) if isinstance(obj, dict) else obj
    return obj.nbytes if isinstance(obj, torch.Tensor) else sum(map(tensor_bytes, obj)) if isinstance(obj, list | tuple) else 0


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


def save_checkpoint(path: Path, state: dict, progress: "Progress", run_left: str = "?") -> None:
    """torch.save via ProgressFile; a Ctrl-C or SIGTERM in it (torch would fail) is held, then raised before the rename."""

    def write(tmp: Path) -> None:
        held = []
        handlers = [signal.signal(s, lambda signum, _: held.append(signum)) for s in STOP_SIGNALS]
        try:
            with open(tmp, "wb") as f:
                torch.save({"script": SCRIPT, **state}, ProgressFile(f, path.name, tensor_bytes(state), progress, run_left))
        finally:
            for s, handler in zip(STOP_SIGNALS, handlers):
                signal.signal(s, handler)
        if held:
            signal.raise_signal(held[0])

    atomic_write(path, write)


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2)))


def make_run_dir(run_dir: Path, args: Args) -> None:
    """Create --run-dir and check that this run can write its files there, or stop with one line (leaving nothing)."""
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):  # os.path: no raise, e.g. on a name too long
        fail(f"--run-dir {run_dir}: is a file, not a directory")
    for name in ["summary.json", "checkpoint.pt", *(["model.pt"] if args.save_model else [])]:
        if os.path.isdir(run_dir / name):
            fail(f"--run-dir {run_dir}: {name} there is a directory, so this run could not write it")
    if args.capture_video and os.path.exists(run_dir / "videos") and not os.path.isdir(run_dir / "videos"):
        fail(f"--run-dir {run_dir}: videos there is not a directory, so --capture-video could not write to it")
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


class Progress:
    """A progress line at most every `interval` seconds (due()); eta() is a phase's time left at its measured rate."""

    def __init__(self, interval: float):
        self.interval, self.last = interval, time.time()

    def due(self, force: bool = False) -> bool:
        if due := force or time.time() - self.last >= self.interval:
            self.last = time.time()
        return due


def hms(seconds: float | None) -> str:
    s = int(max(seconds, 0)) if seconds is not None and math.isfinite(seconds) else None
    return "?" if s is None else f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def eta(done: float, total: float, since: float) -> str:
    """the time left for `total` at the rate of `done` since `since` (a time.time()), as h:mm:ss"""
    return hms((total - done) * (time.time() - since) / done if done > 0 else None)


def run_eta(args: Args, global_step: int, learn_since: tuple | None) -> str:
    """The run's time left at the rate since this process's first update ('?' before it; the final evaluation not in)."""
    return eta(global_step - learn_since[0], args.total_timesteps - learn_since[0], learn_since[1]) if learn_since else "?"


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
    ckpt, loaded = eval_checkpoint(args) if args.eval_only else (None, None)  # the checkpoint sets the model's args
    game = game_name(args.env)
    run_dir = Path(args.run_dir or f"runs/{game}__{args.exp_name}__{args.seed}__{int(time.time())}")
    make_run_dir(run_dir, args)
    stop_on_signals(run_dir, args.eval_only)
    resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", STATE_KEYS) if args.resume else None
    if resumed:
        check_resume(resumed["args"], args)
    if args.track:
        import wandb

        wandb_args = dict(sync_tensorboard=True, config=vars(args), name=run_dir.name, save_code=True)
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, **wandb_args)
    writer = SummaryWriter(str(run_dir), purge_step=resumed["global_step"] + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    machine_info = machine(device, args.bf16)

    env = make_env(game)
    num_actions = int(env.action_space.n)
    model = (loaded if args.eval_only else SPRModel(num_actions, args)).to(device)
    support = torch.linspace(args.v_min, args.v_max, args.n_atoms, device=device)
    name = "SPR+PLSM" if args.plsm else "SPR"  # PLSM: the name
    print(f"{name} on {game}: {num_actions} actions, device {device}, run dir {run_dir}")
    global_step, start_time, wall_before, eval_curve = ckpt["global_step"] if ckpt else 0, time.time(), 0.0, []
    progress = Progress(args.progress_interval)
    if not args.eval_only:
        learner = make_learner(model)
        optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)
        buffer = ReplayBuffer(min(args.buffer_size, args.total_timesteps), args.pri_alpha)
        parts = dict(model=model, optimizer=optimizer, buffer=buffer, **{k: learner[k] for k in ("target_q", "spr_target")})
        env.action_space.seed(args.seed)
        frame, info = env.reset(seed=args.seed)
        loop = (push_frame(np.zeros((4, 84, 84), np.uint8), frame), info["lives"], 0, 0.0, 0, math.nan, 0, 0, {}, 0)
        if resumed:  # every part's, RNG's and the env's state, the loop's (LOOP_KEYS) and the counters
            loop, (global_step, wall_before, eval_curve) = restore(resumed, parts, env)
            empty = "" if "buffer" in resumed else " with an empty replay buffer (--no-checkpoint-buffer)"
            print(f"resumed from {run_dir / 'checkpoint.pt'} at global_step={global_step}{empty}")
        stack, lives, life_pos, ep_return, ep_length, last_return, skipped, updates, sums, count = loop
        step_base, learn_since = global_step, None  # learn_since: (step, time) of this process's first update, for the ETA
        period = (global_step, updates, skipped)  # since the last evaluation: a period of nothing but skipped updates

        while global_step < args.total_timesteps:
            # ALGO LOGIC: uniformly random actions before learning starts, then NoisyNets (epsilon 0)
            if global_step < args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    obs = torch.from_numpy(stack).to(device)[None].float() / 255.0
                    action = int(q_values(model.qnet(obs), support).argmax())
            frame, reward, terminated, truncated, info = env.step(action)
            life_lost = info["lives"] < lives and not terminated
            lives, ep_return, ep_length = info["lives"], ep_return + reward, ep_length + 1
            done = terminated or truncated or life_lost  # training: terminal on life loss
            buffer.add(stack[-1], life_pos, action, np.sign(reward), float(done))
            global_step += 1
            if terminated or truncated:
                writer.add_scalar("charts/episodic_return", ep_return, global_step)
                writer.add_scalar("charts/episodic_length", ep_length, global_step)
                last_return, ep_return, ep_length = ep_return, 0.0, 0
                frame, info = env.reset()
                lives = info["lives"]
            stack = push_frame(stack, None) if done else stack
            stack, life_pos = push_frame(stack, frame), 0 if done else life_pos + 1

            ready = global_step >= args.learning_starts and buffer.size >= args.learning_starts
            if ready and buffer.valid_mask(args.n_step, args.jumps).any():
                learn_since = learn_since or (global_step - 1, time.time())
                prog = (global_step - args.learning_starts) / max(1, args.pri_beta_steps - args.learning_starts)
                beta_is = args.pri_beta0 + (1 - args.pri_beta0) * min(1.0, max(0.0, prog))  # annealed linearly to 1
                for _ in range(args.updates_per_step):
                    np_batch = buffer.sample(args.batch_size, beta_is, args.n_step, args.jumps, args.gamma, args.n_step_done)
                    kl, values = update(model, learner, optimizer, np_batch, args, support, device)
                    if kl is None:  # nothing was stepped
                        if bad := first_nonfinite({"model": model}):  # the previous step's: no later batch can be finite
                            helps = " (--skip-nonfinite cannot help)" if args.skip_nonfinite else ""
                            stop_nonfinite(f"parameter {bad}{helps}", updates + skipped, global_step, run_dir)
                        if not args.skip_nonfinite:
                            term = next(k for k, v in values.items() if not math.isfinite(v))
                            stop_nonfinite(f"loss term {term}", updates + skipped + 1, global_step, run_dir)
                        skipped += 1
                        writer.add_scalar("charts/skipped_updates", skipped, global_step)  # rare: logged when it happens
                        continue
                    buffer.update_priorities(np_batch["idx"], kl)
                    updates, sums, count = updates + 1, {k: v + sums.get(k, 0.0) for k, v in values.items()}, count + 1

            sps = (global_step - step_base) / (time.time() - start_time)
            if progress.due(force=global_step == args.total_timesteps):  # checked every step: a training step is slow
                when = f"run ETA {run_eta(args, global_step, learn_since)}"
                if learn_since is None:  # the random prefill is far faster than training: its own ETA
                    left = max(args.learning_starts - global_step, args.learning_starts - buffer.size)
                    prefill = eta(global_step - step_base, global_step - step_base + left, start_time)
                    when = f"ETA {prefill} for the random prefill, {when}"
                terms = "".join(f" {k}={v / count:.4f}" for k, v in sums.items() if "step" not in k)
                shown = "-" if math.isnan(last_return) else last_return  # no game has ended yet; SPS < 10 with a decimal
                shown_sps = round(sps, 1)  # 9.97 shows as 10, not 10.0
                line = f"global_step={global_step} SPS={shown_sps:.{int(shown_sps < 10)}f} episodic_return={shown}{terms}"
                print(f"{line}, {when}", flush=True)
            if global_step % args.log_freq == 0 or global_step == args.total_timesteps:
                writer.add_scalar("charts/SPS", int(sps), global_step)
                for k, v in sums.items():
                    writer.add_scalar(f"stats/{k}" if k.endswith("_norm") else f"losses/{k}", v / count, global_step)
                sums, count = {}, 0
            evaluating = args.eval_freq and global_step % args.eval_freq == 0 or global_step == args.total_timesteps
            checkpointing = args.checkpoint_freq and global_step % args.checkpoint_freq == 0
            if (evaluating or checkpointing) and (bad := first_nonfinite({"model": model})):  # the last step's parameters
                stop_nonfinite(f"parameter {bad}", updates + skipped, global_step, run_dir)
            if evaluating and updates == period[1] and skipped > period[2]:  # --skip-nonfinite skipped the whole period
                what = (
                    f"loss in all {skipped - period[2]} updates from global_step {period[0]} (--skip-nonfinite skipped them)"
                )
                stop_nonfinite(what, updates + skipped, global_step, run_dir)
            period = (global_step, updates, skipped) if evaluating else period
            if evaluating and global_step < args.total_timesteps:
                left = run_eta(args, global_step, learn_since)
                returns, cut = evaluate(model.qnet, game, args, args.eval_freq_episodes, support, device, None, progress, left)
                eval_curve.append([global_step, float(np.mean(returns))])
                writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
                print(eval_line(global_step, returns, cut, args), flush=True)
            if checkpointing and global_step < args.total_timesteps:
                loop = (stack, lives, life_pos, ep_return, ep_length, last_return, skipped, updates, sums, count)
                state = training_state(args, parts, env, loop, global_step, eval_curve, wall_before + time.time() - start_time)
                save_checkpoint(run_dir / "checkpoint.pt", state, progress, run_eta(args, global_step, learn_since))
        if args.save_model:
            state = {"args": asdict(args), "model": model.state_dict(), "num_actions": num_actions, "global_step": global_step}
            save_checkpoint(run_dir / "model.pt", state, progress)
            print(f"model saved to {run_dir / 'model.pt'}")
    env.close()
    train_time = time.time() - start_time

    print(f"evaluating over {args.eval_episodes} episodes (cut at {args.eval_max_steps} steps)", flush=True)
    video = run_dir / "videos" / "eval.mp4" if args.capture_video else None
    returns, cut = evaluate(model.qnet, game, args, args.eval_episodes, support, device, video, progress)
    eval_curve.append([global_step, float(np.mean(returns))])
    writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
    hns = None if cut else human_normalized_score(game, eval_curve[-1][1])  # an HNS only for the protocol's complete games
    print(f"{eval_line(global_step, returns, cut, args)}, {game} HNS {'-' if hns is None else f'{hns:.3f}'}", flush=True)
    sps = 0.0 if args.eval_only else (global_step - (resumed["global_step"] if resumed else 0)) / train_time
    summary = dict(script=SCRIPT, env=game, seed=args.seed, plsm=args.plsm, beta=args.beta, global_step=global_step)
    summary |= dict(wall_time_s=wall_before + time.time() - start_time, sps=sps, args=asdict(args), machine=machine_info)
    summary |= dict(eval_return_mean=eval_curve[-1][1], eval_return_std=float(np.std(returns)), eval_returns=returns)
    summary |= dict(eval_curve=eval_curve, eval_truncated=cut, human_normalized_score=hns)
    write_json(run_dir / "summary.json", summary)
    print(f"wrote {run_dir / 'summary.json'}")
    writer.close()
    if args.track:
        wandb.finish()
