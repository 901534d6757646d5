# docs and experiment results can be found at docs/tdmpc2_plsm.md
"""TD-MPC2 (Hansen, Su & Wang, ICLR 2024; single task) with Parsimonious Latent Space Model dynamics (Saanum et al. 2024).

PLSM:     z = e(s),  h = f(z, a),  z' = SimNorm(z + d(h, a)),  loss += beta * ||h||^2
TD-MPC2:  z = e(s),  z' = d(z, a) (ends in SimNorm)                                    (--no-plsm, the original)
Both: reward R(z, a) and an ensemble of Qs by two-hot regression, a max-entropy policy prior, MPPI planning over z.
"""

import difflib
import functools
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
import timeit
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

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
    """seed of the experiment (python, numpy, torch and both environments)"""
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
    """record the first episode of every evaluation to {run_dir}/videos/ (renders through MUJOCO_GL, default egl)"""
    run_dir: str | None = None
    """where outputs go; default runs/{env}__{exp_name}__{seed}__{unix_time}"""
    save_model: bool = False
    """save the world model to {run_dir}/model.pt at the end"""
    eval_only: bool = False
    """only evaluate --checkpoint's model, planning with its settings (run control flags come from the command line)"""
    checkpoint: str | None = None
    """a model.pt (or a run's checkpoint.pt) to evaluate with --eval-only"""
    checkpoint_freq: int = 1000
    """write the whole training state to {run_dir}/checkpoint.pt every N env steps, at an episode's end (0: never)"""
    checkpoint_buffer: bool = True
    """keep the replay buffer in checkpoint.pt; without it a resumed run no longer matches an uninterrupted one"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt (on CPU the same seed then gives the same numbers)"""
    skip_nonfinite: bool = False
    """skip an update whose loss is not finite (counted in charts/skipped_updates) instead of stopping the run"""
    bf16: bool = False
    """autocast the matmuls to bfloat16; weights, Adam's state, losses, targets and MPPI scores stay fp32"""
    compile: bool = False
    """torch.compile the plan's value estimate and the model loss (tdmpc2's compile); dropout then draws differently"""
    progress_interval: float = 10.0
    """seconds between progress lines on the terminal (training, pretraining updates, evaluation); 0 prints them all"""

    # Environment arguments (tdmpc2:envs/dmcontrol.py)
    env: str = "acrobot-swingup"
    """the DeepMind Control task, DOMAIN-TASK (e.g. walker-walk, finger-turn_hard, cup-catch)"""
    action_repeat: int = 2
    """env steps per agent decision (rewards summed); tdmpc2 uses 2 for every DMC task"""
    episode_length: int = 1000
    """env steps per episode (DMC's 1000; tdmpc2's Timeout of 500 decisions)"""
    total_timesteps: int = 1_000_000
    """env steps of training"""
    learning_starts: int | None = None
    """env steps of random actions before the first updates; default tdmpc2's max(1000, 5 x L decisions) x repeat"""
    eval_freq: int = 100_000
    """evaluate every N env steps, at the end of an episode, and at the end (tdmpc2: every 50k decisions)"""
    eval_episodes: int = 10
    """episodes per evaluation (tdmpc2: 10)"""
    buffer_size: int | None = None
    """replay capacity in env steps; default tdmpc2's 1M decisions (1M x action repeat env steps)"""

    # Algorithm specific arguments (tdmpc2:config.yaml, common/__init__.py)
    model_size: int = 5
    """tdmpc2's model size in M parameters, one of 1, 5, 19, 48, 317 (sets the next five flags unless given)"""
    latent_dim: int | None = None
    """|z| (model size 1: 128, 5: 512, 19 and 48: 768, 317: 1376); a multiple of --simnorm-dim"""
    mlp_dim: int | None = None
    """hidden units of the dynamics, reward, query, policy and Q networks (1: 384, 5: 512, 19: 1024, 48: 1792, 317: 4096)"""
    enc_dim: int | None = None
    """hidden units of the state encoder (1 and 5: 256, 19: 1024, 48: 1792, 317: 4096)"""
    num_enc_layers: int | None = None
    """layers of the state encoder (1 and 5: 2, 19: 3, 48: 4, 317: 5)"""
    num_q: int | None = None
    """Q-functions in the ensemble (1: 2, 317: 8, otherwise 5)"""
    simnorm_dim: int = 8
    """SimNorm's group size: z is a product of simplices of this many entries"""
    dropout: float = 0.01
    """dropout in the first layer of every Q-function"""
    batch_size: int = 256
    """the batch size (sub-trajectories of horizon + 1 steps)"""
    learning_rate: float = 3e-4
    """Adam's learning rate (tdmpc2's lr)"""
    enc_lr_scale: float = 0.3
    """the encoder's learning rate is --learning-rate x this"""
    grad_clip_norm: float = 20.0
    """gradient norm clip of the model and of the policy updates"""
    consistency_coef: float = 20.0
    """weight of the latent consistency loss (the paper's table has 2: a typo, tdmpc2 issue #21)"""
    reward_coef: float = 0.1
    """weight of the reward loss"""
    value_coef: float = 0.1
    """weight of the value loss"""
    rho: float = 0.5
    """weight rho^t of the t-th step's losses"""
    tau: float = 0.01
    """target Q lerp rate (every update), and the RunningScale's"""
    discount: float | None = None
    """the discount; default tdmpc2's heuristic from the episode's decisions L: clip((L/5 - 1)/(L/5), 0.95, 0.995)"""
    horizon: int = 3
    """planning and training horizon H"""
    iterations: int | None = None
    """MPPI iterations per plan; default 6, 8 when the task has >= 20 action dimensions (tdmpc2's heuristic)"""
    num_samples: int = 512
    """action sequences per MPPI iteration, the policy's trajectories included"""
    num_elites: int = 64
    """elite sequences that refit the sampling distribution"""
    num_pi_trajs: int = 24
    """of --num-samples, sequences rolled out by the policy prior"""
    temperature: float = 0.5
    """MPPI temperature of the elite scores"""
    min_std: float = 0.05
    """MPPI's lower std bound"""
    max_std: float = 2.0
    """MPPI's initial std and upper bound"""
    log_std_min: float = -10.0
    """the policy's lower log-std bound"""
    log_std_max: float = 2.0
    """the policy's upper log-std bound"""
    entropy_coef: float = 1e-4
    """weight of the policy's entropy (scaled by the action dimension)"""
    num_bins: int = 101
    """bins of the two-hot regression of rewards and values"""
    vmin: float = -10.0
    """lowest bin, in symlog space"""
    vmax: float = 10.0
    """highest bin, in symlog space"""

    # PLSM specific arguments
    plsm: bool = True  # PLSM: the switch between PLSM's dynamics and TD-MPC2's
    """PLSM dynamics z' = SimNorm(z + d(f(z, a), a)) with beta * ||h||^2; --no-plsm is TD-MPC2's z' = d(z, a)"""
    beta: float | None = None  # PLSM: the regulariser's weight
    """weight of the PLSM regulariser beta * ||h||^2; default 0.1, and 0.001 for humanoid (the paper's TD-MPC values)"""
    plsm_residual: Literal["z", "log-z"] = "z"  # PLSM: where the residual adds
    """where d(h, a) adds: "z" is SimNorm(z + d(h, a)); "log-z" is SimNorm(log z + d(h, a)), an exact identity at d = 0"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/tdmpc2_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294957295]",  # numpy seeds are < 2^32, and the eval env's seed adds 10000
    "beta": "[0, inf)",  # PLSM: the regulariser's weight is not negative
    "checkpoint_freq": "[0, inf)", "progress_interval": "[0, inf)", "action_repeat": "[1, inf)",
    "episode_length": "[1, inf)", "total_timesteps": "[1, inf)", "learning_starts": "[0, inf)", "eval_freq": "[1, inf)",
    "eval_episodes": "[1, inf)", "buffer_size": "[1, inf)", "model_size": "[1, 317]", "latent_dim": "[1, inf)",
    "mlp_dim": "[1, inf)", "enc_dim": "[1, inf)", "num_enc_layers": "[1, inf)", "num_q": "[2, inf)",
    "simnorm_dim": "[1, inf)", "dropout": "[0, 1)", "batch_size": "[1, inf)", "learning_rate": "(0, inf)",
    "enc_lr_scale": "[0, inf)", "grad_clip_norm": "(0, inf)", "consistency_coef": "[0, inf)", "reward_coef": "[0, inf)",
    "value_coef": "[0, inf)", "rho": "(0, 1]", "tau": "(0, 1]", "discount": "(0, 1]", "horizon": "[1, inf)",
    "iterations": "[1, inf)", "num_samples": "[1, inf)", "num_elites": "[1, inf)", "num_pi_trajs": "[0, inf)",
    "temperature": "(0, inf)", "min_std": "(0, inf)", "max_std": "(0, inf)", "log_std_min": "(-inf, inf)",
    "log_std_max": "(-inf, inf)", "entropy_coef": "[0, inf)", "num_bins": "[2, inf)", "vmin": "(-inf, inf)",
    "vmax": "(-inf, inf)",
}  # fmt: skip
# tdmpc2:common/__init__.py MODEL_SIZE (num_q 5 from config.yaml where a size does not set it)
MODEL_SIZE = {
    1: {"enc_dim": 256, "mlp_dim": 384, "latent_dim": 128, "num_enc_layers": 2, "num_q": 2},
    5: {"enc_dim": 256, "mlp_dim": 512, "latent_dim": 512, "num_enc_layers": 2, "num_q": 5},
    19: {"enc_dim": 1024, "mlp_dim": 1024, "latent_dim": 768, "num_enc_layers": 3, "num_q": 5},
    48: {"enc_dim": 1792, "mlp_dim": 1792, "latent_dim": 768, "num_enc_layers": 4, "num_q": 5},
    317: {"enc_dim": 4096, "mlp_dim": 4096, "latent_dim": 1376, "num_enc_layers": 5, "num_q": 8},
}
# what --eval-only reads from the command line; everything else comes from the checkpoint, so it plans as the run did
EVAL_FROM_CLI = ("exp_name", "seed", "torch_deterministic", "cuda", "track", "wandb_project_name", "wandb_entity",
                 "capture_video", "run_dir", "save_model", "eval_only", "checkpoint", "checkpoint_freq",
                 "checkpoint_buffer", "resume", "skip_nonfinite", "episode_length", "eval_episodes", "compile",
                 "progress_interval")  # fmt: skip
# what a resumed run may change; any other difference would change the run (--compile: the same model, other draws)
RESUME_MAY_CHANGE = ("total_timesteps", "checkpoint_freq", "checkpoint_buffer", "resume", "run_dir", "track",
                     "wandb_project_name", "wandb_entity", "save_model", "capture_video", "cuda", "compile",
                     "progress_interval")  # fmt: skip
# the counters that checkpoint.pt holds beside the networks, the optimisers, the replay buffer and the RNG states
COUNTERS = ("global_step", "n_updates", "skipped", "eval_curve", "eval_returns", "train_time")


def resolve_defaults(args: Args) -> Args:
    """Fill the model size's dimensions and the step defaults, so that saved arguments record concrete values."""
    for k, v in MODEL_SIZE.get(args.model_size, {}).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    decisions = max(args.episode_length // max(args.action_repeat, 1), 1)
    if args.learning_starts is None:
        args.learning_starts = max(1000, 5 * decisions) * args.action_repeat
    if args.buffer_size is None:
        args.buffer_size = 1_000_000 * args.action_repeat
    if args.beta is None:  # PLSM: the paper's TD-MPC choice, 0.001 for humanoid-walk and 0.1 elsewhere
        args.beta = 1e-3 if args.env.partition("-")[0] == "humanoid" else 0.1  # PLSM: beta's default per task
    if args.discount is None and args.episode_length > 0 and args.action_repeat > 0:
        frac = decisions / 5  # tdmpc2's _get_discount: (L/5 - 1) / (L/5) for L decisions, clipped to [0.95, 0.995]
        args.discount = min(max((frac - 1) / frac, 0.95), 0.995)
    return args


def replay_capacity(args: Args) -> int:
    """whole episodes the replay buffer holds (tdmpc2: min(buffer_size, steps))"""
    return max(1, min(args.buffer_size, args.total_timesteps) // args.episode_length)


def parse_env(name: str) -> tuple[str, str]:
    """DOMAIN-TASK -> a (domain, task) of dm_control.suite; cup is ball_in_cup, and finger-turn-hard is finger-turn_hard."""
    from dm_control import suite

    domain, _, task = name.partition("-")
    domain, task = {"cup": "ball_in_cup"}.get(domain, domain), task.replace("-", "_")
    if (domain, task) not in suite.ALL_TASKS:
        names = {f"{d}-{t}".replace("_", "-"): f"{d}-{t}" for d, t in suite.ALL_TASKS}
        close = [names[n] for n in difflib.get_close_matches(name.lower().replace("_", "-"), names, n=3, cutoff=0.6)]
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        fail(f"--env {name} is not a DeepMind Control task{hint} (every task: dm_control.suite.ALL_TASKS as DOMAIN-TASK)")
    return domain, task


class DMCEnv:
    """A dm_control task as tdmpc2's envs/dmcontrol.py builds it: flat float32 states, action repeat summing rewards,
    a fixed episode length (its Timeout wrapper). Actions in [-1, 1] (tdmpc2's action_scale wrapper is the identity)."""

    def __init__(self, domain: str, task: str, seed: int, action_repeat: int, episode_length: int):
        from dm_control import suite

        self.env = suite.load(domain, task, task_kwargs={"random": seed}, visualize_reward=False)
        self.action_repeat, self.episode_length, self.t = action_repeat, episode_length, 0
        self.camera_id = 2 if domain == "quadruped" else 0
        spec = self.env.action_spec()
        if not (np.all(spec.minimum == -1) and np.all(spec.maximum == 1)):
            fail(f"{domain}-{task}'s actions are not in [-1, 1], where TD-MPC2's tanh policy acts")
        self.action_dim, self.dtype = spec.shape[0], spec.dtype
        self.obs_dim = sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values())
        limit = math.ceil(getattr(self.env, "_step_limit", math.inf) - 1e-6)  # the task's time limit, in env steps
        if episode_length > limit:  # checked before the run dir exists; the episode loop checks the ends as well
            fail(f"--episode-length {episode_length} must be at most {limit}, where {domain}-{task}'s episodes end")

    def _flat(self, time_step) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in time_step.observation.values()])

    def reset(self) -> np.ndarray:
        self.t = 0
        return self._flat(self.env.reset())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        reward = 0.0
        for _ in range(self.action_repeat):
            time_step = self.env.step(action.astype(self.dtype))
            reward += time_step.reward or 0.0
            self.t += 1
            if time_step.last():
                break
        # DMC never terminates: an episode ends at the time limit, and TD targets bootstrap through it (tdmpc2)
        return self._flat(time_step), float(reward), time_step.last() or self.t >= self.episode_length

    def render(self, size: int = 256) -> np.ndarray:
        return self.env.physics.render(size, size, camera_id=self.camera_id)


class ReplayBuffer:
    """tdmpc2's Buffer (torchrl SliceSampler, strict_length): whole episodes on the training device, uniform windows of
    horizon + 1 observations inside one episode. Episode e: obs[e, 0..L], and action / reward[e, t] taken at obs[e, t]."""

    def __init__(self, capacity_episodes: int, ep_len: int, obs_dim: int, act_dim: int, horizon: int, device):
        self.capacity, self.ep_len, self.horizon, self.episodes = capacity_episodes, ep_len, horizon, 0
        self.obs = torch.zeros(capacity_episodes, ep_len + 1, obs_dim, device=device)
        self.action = torch.zeros(capacity_episodes, ep_len, act_dim, device=device)
        self.reward = torch.zeros(capacity_episodes, ep_len, device=device)
        self.steps = torch.arange(horizon + 1, device=device)

    def add(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> None:
        """obs (L + 1, obs_dim), action (L, act_dim), reward (L,); the ring overwrites the oldest episode"""
        e = self.episodes % self.capacity
        self.obs[e], self.action[e], self.reward[e] = obs, action, reward
        self.episodes += 1

    def sample(self, batch_size: int):
        """obs (H+1, B, obs), action (H, B, act), reward (H, B, 1): every start 0..L-H of every stored episode alike"""
        dev = self.obs.device
        ep = torch.randint(min(self.episodes, self.capacity), (batch_size, 1), device=dev)
        t = torch.randint(self.ep_len - self.horizon + 1, (batch_size, 1), device=dev) + self.steps  # (B, H+1)
        obs = self.obs[ep, t].transpose(0, 1)
        return obs, self.action[ep, t[:, :-1]].transpose(0, 1), self.reward[ep, t[:, :-1]].transpose(0, 1)[..., None]

    def state_dict(self) -> dict:
        n = min(self.episodes, self.capacity)
        return {"episodes": self.episodes, **{k: getattr(self, k)[:n].cpu() for k in ("obs", "action", "reward")}}

    def load_state_dict(self, state: dict) -> None:
        self.episodes, n = state["episodes"], len(state["obs"])
        for k in ("obs", "action", "reward"):
            getattr(self, k)[:n] = state[k].to(self.obs.device)


# ALGO LOGIC: the networks (tdmpc2:common/layers.py, common/world_model.py)
def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


def two_hot(x: torch.Tensor, args: Args) -> torch.Tensor:
    """tdmpc2's math.two_hot: scalars (N, 1) -> soft two-hot targets (N, num_bins) over symlog(x) in [vmin, vmax]"""
    bin_size = (args.vmax - args.vmin) / (args.num_bins - 1)
    pos = (symlog(x).clamp(args.vmin, args.vmax)[:, 0] - args.vmin) / bin_size
    idx = pos.floor().long().clamp(0, args.num_bins - 1)  # the clamp keeps a NaN target's index valid: its loss is NaN
    offset = (pos - idx)[:, None]
    out = torch.zeros(len(x), args.num_bins, device=x.device, dtype=x.dtype)
    out.scatter_(1, idx[:, None], 1 - offset)
    return out.scatter(1, (idx[:, None] + 1) % args.num_bins, offset)  # at vmax the offset is 0: the wrap adds nothing


def two_hot_inv(logits: torch.Tensor, args: Args) -> torch.Tensor:
    """tdmpc2's math.two_hot_inv: logits (..., num_bins) -> scalars (..., 1), symexp of the softmax-weighted bin"""
    bins = torch.linspace(args.vmin, args.vmax, args.num_bins, device=logits.device, dtype=logits.dtype)
    return symexp((F.softmax(logits, -1) * bins).sum(-1, keepdim=True))


def soft_ce(logits: torch.Tensor, target: torch.Tensor, args: Args) -> torch.Tensor:
    """cross-entropy of logits (N, bins) against the two-hot targets of scalars (N, 1): (N, 1)"""
    return -(two_hot(target, args) * F.log_softmax(logits, -1)).sum(-1, keepdim=True)


class Mish(torch.autograd.Function):
    """tdmpc2's Mish, x tanh(softplus(x)), with one exp (F.mish spends three): for u = e^x, tanh(log(1 + u)) =
    n / (n + 2), n = u (u + 2); the backward recomputes u: d/dx = t + x (1 - t^2) u / (1 + u). Accuracy: see docs."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        u = torch.exp(x.clamp(max=20.0))  # beyond 20, t = 1 in float32, and e^x would overflow n
        n = u * (u + 2)
        return x * (n / (n + 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        u = x.clamp(max=20.0).exp_()
        sigmoid = u / (u + 1)
        t = u.mul_(u + 2).div_(u + 2)  # in place: n = u (u + 2), then t = n / (n + 2)
        return torch.addcmul(torch.ones_like(t), t, t, value=-1).mul_(x).mul_(sigmoid).add_(t).mul_(grad)


def simnorm(x: torch.Tensor, group: int) -> torch.Tensor:
    """tdmpc2's SimNorm: a softmax over each group of `group` entries, so z lies on a product of simplices"""
    return F.softmax(x.unflatten(-1, (-1, group)), -1).flatten(-2)


class NormedLinear(nn.Linear):
    """tdmpc2's NormedLinear: Linear, LayerNorm, then Mish (SimNorm on a last layer; dropout: the Qs', in QEnsemble)"""

    def __init__(self, inp: int, out: int, simnorm_dim: int = 0):
        super().__init__(inp, out)
        self.ln, self.simnorm_dim = nn.LayerNorm(out), simnorm_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.ln(super().forward(x))
        return simnorm(x, self.simnorm_dim) if self.simnorm_dim else Mish.apply(x)


def mlp(inp: int, hidden: list[int], out: int, simnorm_dim: int = 0) -> nn.Sequential:
    """tdmpc2's layers.mlp: NormedLinear hidden layers, then a NormedLinear with SimNorm (simnorm_dim) or a Linear"""
    dims = [inp, *hidden]
    layers = [NormedLinear(a, b) for a, b in zip(dims, dims[1:])]
    last = NormedLinear(dims[-1], out, simnorm_dim=simnorm_dim) if simnorm_dim else nn.Linear(dims[-1], out)
    return nn.Sequential(*layers, last)


class QEnsemble(nn.Module):
    """tdmpc2's Ensemble of num_q mlp(z + a, [M, M], num_bins, dropout) as stacked weights (one batched matmul per
    layer, what its torch.vmap computes), dropout in the first layer only, different masks per member."""

    def __init__(self, num_q: int, inp: int, hidden: int, out: int, dropout: float):
        super().__init__()
        self.dropout = dropout
        dims = [inp, hidden, hidden, out]
        self.w = nn.ParameterList([nn.init.trunc_normal_(torch.empty(num_q, a, b), std=0.02) for a, b in zip(dims, dims[1:])])
        self.b = nn.ParameterList([torch.zeros(num_q, 1, b) for b in dims[1:]])
        self.ln_w = nn.ParameterList([torch.ones(num_q, 1, hidden) for _ in range(2)])
        self.ln_b = nn.ParameterList([torch.zeros(num_q, 1, hidden) for _ in range(2)])
        with torch.no_grad():
            self.w[2].zero_()  # tdmpc2 zeroes the Qs' last layer weights

    def forward(self, x: torch.Tensor, idx: torch.Tensor | None = None, dropout: bool = False) -> torch.Tensor:
        """x (N, inp) -> logits (Q, N, out) of every member, or of members idx"""
        pick = (lambda p: p) if idx is None else (lambda p: p[idx])
        y = x.expand(len(pick(self.w[0])), *x.shape)
        for i in range(3):
            y = torch.baddbmm(pick(self.b[i]), y, pick(self.w[i]))
            if i < 2:
                y = F.dropout(y, self.dropout, True) if (i == 0 and dropout and self.dropout) else y
                y = Mish.apply(F.layer_norm(y, y.shape[-1:]) * pick(self.ln_w[i]) + pick(self.ln_b[i]))
        return y


class WorldModel(nn.Module):
    """tdmpc2's WorldModel for states: encoder, dynamics, reward, policy prior and the Q ensemble (+ its target copy)."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        L, M, self.args, self.plsm, self.act_dim = args.latent_dim, args.mlp_dim, args, args.plsm, act_dim  # PLSM: the switch
        self._encoder = mlp(obs_dim, max(args.num_enc_layers - 1, 1) * [args.enc_dim], L, simnorm_dim=args.simnorm_dim)
        if args.plsm:  # PLSM: the query network, and dynamics without their own SimNorm
            self._query = mlp(L + act_dim, [M, M], L)  # PLSM: h = f(z, a), a linear last layer so that h can shrink to 0
            self._dynamics = mlp(L + act_dim, [M, M], L)  # PLSM: d(h, a); SimNorm moves after the residual
        else:  # PLSM: (the branch of --no-plsm)
            self._dynamics = mlp(L + act_dim, [M, M], L, simnorm_dim=args.simnorm_dim)  # TD-MPC2's z' = d(z, a)
        self._reward = mlp(L + act_dim, [M, M], args.num_bins)
        self._pi = mlp(L, [M, M], 2 * act_dim)
        for m in self.modules():  # tdmpc2's init.weight_init
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        nn.init.zeros_(self._reward[-1].weight)  # tdmpc2 zeroes the reward's last layer weights
        self._Qs = QEnsemble(args.num_q, L + act_dim, M, args.num_bins, args.dropout)
        self._target_Qs = QEnsemble(args.num_q, L + act_dim, M, args.num_bins, args.dropout).requires_grad_(False)
        self._target_Qs.load_state_dict(self._Qs.state_dict())

    # every output comes back in its input's dtype (a no-op without --bf16), so only the matmuls run in bfloat16
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self._encoder(obs).to(obs.dtype)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(z', h): the one place that PLSM changes. h is None for TD-MPC2."""
        x = torch.cat([z, a], -1)
        if not self.plsm:  # PLSM: TD-MPC2's z' = d(z, a)
            return self._dynamics(x).to(z.dtype), None
        h = self._query(x).to(z.dtype)  # PLSM: the query h = f(z, a)
        delta = self._dynamics(torch.cat([h, a], -1)).to(z.dtype)  # PLSM: d(h, a)
        base = z if self.args.plsm_residual == "z" else torch.log(z.clamp(min=1e-8))  # PLSM: softmax(log z) = z
        return simnorm(base + delta, self.args.simnorm_dim), h  # PLSM: z' = SimNorm(z + d(h, a)), back on the simplices

    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """reward logits (..., num_bins)"""
        return self._reward(torch.cat([z, a], -1)).to(z.dtype)

    def pi(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tdmpc2's WorldModel.pi: (tanh-squashed sample, tanh mean, tdmpc2's scaled entropy (..., 1); see docs)"""
        mean, log_std = self._pi(z).to(z.dtype).chunk(2, -1)
        a = self.args
        log_std = a.log_std_min + 0.5 * (a.log_std_max - a.log_std_min) * (torch.tanh(log_std) + 1)
        eps = torch.randn_like(mean)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.9189385175704956).sum(-1, keepdim=True)  # log N(eps), per sample
        scaled_log_prob = log_prob * self.act_dim
        action = torch.tanh(mean + eps * log_std.exp())
        log_prob = log_prob - torch.log(F.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)  # the tanh's Jacobian
        return action, torch.tanh(mean), -log_prob * (scaled_log_prob / (log_prob + 1e-8))

    def Q(self, z: torch.Tensor, a: torch.Tensor, kind: str = "min", target: bool = False, dropout: bool = False):
        """kind "all": logits (Q, ..., bins) of every member; "min" / "avg": of two members drawn at random, (..., 1)"""
        x = torch.cat([z, a], -1)
        net = self._target_Qs if target else self._Qs
        if kind == "all":
            return net(x.flatten(0, -2), None, dropout).unflatten(1, x.shape[:-1]).to(z.dtype)
        idx = torch.randperm(self.args.num_q, device=z.device)[:2]
        if self.args.num_q == 2:  # both, in either order, which min and mean ignore (and inductor crashes on
            idx = None  # w[randperm(2)] under --compile: see docs)
        q = two_hot_inv(net(x.flatten(0, -2), idx, dropout).to(z.dtype), self.args).unflatten(1, x.shape[:-1])
        return q.min(0).values if kind == "min" else q.sum(0) / 2


class RunningScale(nn.Module):
    """tdmpc2's RunningScale: a lerp (tau) of max(1, the 95th - 5th percentile) of the Qs at the first step"""

    def __init__(self, tau: float):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(1))

    def update(self, x: torch.Tensor) -> None:
        """S <- lerp(S, max(1, p95 - p5 of x), tau), in x's dtype (the model's; tdmpc2's common/scale.py fixes fp32)"""
        q = torch.tensor([0.05, 0.95], device=x.device, dtype=x.dtype)
        p = torch.quantile(x.detach().flatten(1), q, dim=0)
        self.value.lerp_((p[1] - p[0]).clamp(min=1.0), self.tau)


# ALGO LOGIC: planning and the update (tdmpc2:tdmpc2.py)
def autocast(args: Args, device: torch.device) -> torch.autocast:
    """--bf16: the matmuls in bfloat16 under autocast; every network output comes back fp32 (the model's methods cast)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


@torch.no_grad()
def estimate_value(model: WorldModel, z: torch.Tensor, actions: torch.Tensor, args: Args) -> torch.Tensor:
    """tdmpc2's _estimate_value: sum_t gamma^t R(z_t, a_t) + gamma^H avg of 2 random Qs (z_H, pi(z_H)), (N, 1)"""
    G, discount = 0.0, 1.0
    for t in range(len(actions)):
        G = G + discount * two_hot_inv(model.reward(z, actions[t]), args)
        z, _ = model.next(z, actions[t])  # PLSM: next() also returns h, unused here
        discount *= args.discount
    return G + discount * model.Q(z, model.pi(z)[0], "avg")


@torch.no_grad()
def plan(
    model: WorldModel, obs: torch.Tensor, prev_mean: torch.Tensor | None, args: Args, eval_mode: bool, value_fn=estimate_value
):
    """tdmpc2's _plan: MPPI over --num-samples sequences, --num-pi-trajs of them from the policy prior. prev_mean None
    is t0 (an episode's first step). Returns (action in [-1, 1], the mean for the next warm start, stats)."""
    with autocast(args, obs.device):
        H, A, P, dev = args.horizon, model.act_dim, args.num_pi_trajs, obs.device
        z = model.encode(obs[None])
        dtype = z.dtype  # the model's (fp32 under --bf16, where encode casts back): the plan's buffers and draws
        pi_actions = torch.empty(H, P, A, device=dev, dtype=dtype)
        zp = z.expand(P, -1)
        for t in range(H):  # the policy's trajectories, sampled once per plan
            pi_actions[t] = model.pi(zp)[0]
            if t < H - 1:
                zp, _ = model.next(zp, pi_actions[t])  # PLSM: next() also returns h, unused here
        z = z.expand(args.num_samples, -1)
        mean = torch.zeros(H, A, device=dev, dtype=dtype)
        std = torch.full((H, A), args.max_std, device=dev, dtype=dtype)
        if prev_mean is not None:
            mean[:-1] = prev_mean[1:]  # warm start: the previous plan's mean, shifted by one step
        for _ in range(args.iterations):
            noise = torch.randn(H, args.num_samples - P, A, device=dev, dtype=dtype)
            actions = torch.cat([pi_actions, (mean[:, None] + std[:, None] * noise).clamp(-1, 1)], 1)
            value = value_fn(model, z, actions, args).nan_to_num(0)[:, 0]
            elite_value, elite_idx = torch.topk(value, args.num_elites)
            elite_actions = actions[:, elite_idx]
            score = torch.exp(args.temperature * (elite_value - elite_value.max()))
            score = score / score.sum()
            mean = (score[None, :, None] * elite_actions).sum(1) / (score.sum() + 1e-9)
            std = ((score[None, :, None] * (elite_actions - mean[:, None]) ** 2).sum(1) / (score.sum() + 1e-9)).sqrt()
            std = std.clamp(args.min_std, args.max_std)  # no momentum in tdmpc2
        gumbel = -torch.empty_like(score).exponential_().log()
        action = elite_actions[0, (score.log() + gumbel).argmax()]  # tdmpc2's gumbel_softmax_sample: one elite by score
        if not eval_mode:
            action = action + std[0] * torch.randn(A, device=dev, dtype=dtype)
        return action.clamp(-1, 1), mean, {"plan_elite_value": elite_value.mean(), "plan_std": std[0].mean()}


def model_loss(model: WorldModel, batch, args: Args):
    """tdmpc2's _update losses: (total, logged means, detached latents z_0..z_H, per-step terms for tests)."""
    obs, action, reward = batch
    H = args.horizon
    with torch.no_grad():  # TD targets: the online encoder, the policy, min of 2 random target Qs (no dropout)
        next_z = model.encode(obs[1:])
        td = reward + args.discount * model.Q(next_z, model.pi(next_z)[0], "min", target=True)
    z = model.encode(obs[0])
    zs, hs, consistency = [z], [], 0.0  # PLSM: hs keeps the queries
    for t in range(H):
        z, h = model.next(z, action[t])  # PLSM: and the query h_t
        consistency = consistency + F.mse_loss(z, next_z[t]) * args.rho**t  # mean over batch and latent
        zs.append(z)
        hs.append(h)  # PLSM: the queries of the rollout
    _zs = torch.stack(zs[:-1])
    qs = model.Q(_zs, action, "all", dropout=True)  # (Q, H, B, bins); dropout on, as tdmpc2's model.train()
    reward_logits = model.reward(_zs, action)
    rho = args.rho ** torch.arange(H, device=obs.device, dtype=obs.dtype)
    # tdmpc2 loops over t and the Qs; the same means, as one soft_ce each: rew (H,), val (H,) summed over the Qs
    rew = soft_ce(reward_logits.flatten(0, 1), reward.flatten(0, 1), args).view(H, -1).mean(1)
    val = soft_ce(qs.flatten(0, 2), td.expand(len(qs), -1, -1, -1).flatten(0, 2), args).view(len(qs), H, -1).mean(2).sum(0)
    terms = {"consistency_loss": consistency / H, "reward_loss": (rho * rew).sum() / H}
    terms["value_loss"] = (rho * val).sum() / (H * args.num_q)
    total = args.consistency_coef * terms["consistency_loss"] + args.reward_coef * terms["reward_loss"]
    total = total + args.value_coef * terms["value_loss"]
    if args.plsm:  # PLSM: ||h_t||^2 summed over the latent, batch mean, rho-weighted over the horizon, / H
        terms["plsm_reg"] = (rho * torch.stack([h.pow(2).sum(-1).mean() for h in hs])).sum() / H  # PLSM: as consistency
        total = total + args.beta * terms["plsm_reg"]  # PLSM: loss += beta * ||h||^2
    stats = {k: v.detach() * (args.beta if k == "plsm_reg" else 1) for k, v in terms.items()}  # PLSM: beta x, as added
    stats["z_norm"] = zs[0].detach().norm(dim=-1).mean()
    if args.plsm:  # PLSM: the query's norm, logged
        stats["h_norm"] = hs[0].detach().norm(dim=-1).mean()  # PLSM: how much state the query still carries
    return total, stats, torch.stack(zs).detach(), {**terms, "td_target": td}


def policy_loss(model: WorldModel, zs: torch.Tensor, scale: RunningScale, args: Args):
    """tdmpc2's update_pi on detached latents z_0..z_H: -(entropy_coef x scaled entropy + Q / scale), mean over the
    batch, rho^t-weighted mean over time; Q the avg of 2 random Qs (dropout on). Updates the scale first."""
    action, _, entropy = model.pi(zs)
    qs = model.Q(zs, action, "avg", dropout=True)
    scale.update(qs[0])
    qs = qs / scale.value
    rho = args.rho ** torch.arange(len(qs), device=zs.device, dtype=zs.dtype)
    return (-(args.entropy_coef * entropy + qs).mean(dim=(1, 2)) * rho).mean(), entropy.detach().mean()


def make_optimizers(model: WorldModel, args: Args) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """tdmpc2's Adams: the encoder at lr x enc_lr_scale, the rest of the model at lr; the policy's with eps 1e-5 (fused)"""
    rest = [p for n, p in model.named_parameters() if not n.startswith(("_encoder", "_pi", "_target_Qs"))]
    groups = [{"params": model._encoder.parameters(), "lr": args.learning_rate * args.enc_lr_scale}, {"params": rest}]
    optim = torch.optim.Adam(groups, lr=args.learning_rate, fused=True)
    return optim, torch.optim.Adam(model._pi.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)


def update(model: WorldModel, optim, pi_optim, scale: RunningScale, buffer: ReplayBuffer, args: Args, loss_fn=model_loss):
    """One tdmpc2 update: the model step, the policy step (gradients reach pi alone), the target Qs' lerp. Returns the
    stats as tensors (no host sync unless --skip-nonfinite), or None for a skipped non-finite update."""
    batch = buffer.sample(args.batch_size)
    with autocast(args, batch[0].device):
        total, stats, zs, _ = loss_fn(model, batch, args)
    if args.skip_nonfinite and not torch.isfinite(total):
        return None
    optim.zero_grad(set_to_none=True)
    total.backward()
    params = [p for g in optim.param_groups for p in g["params"]]
    stats["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, args.grad_clip_norm)
    optim.step()
    pi_params = list(model._pi.parameters())
    with autocast(args, zs.device):
        pi_loss, stats["pi_entropy"] = policy_loss(model, zs, scale, args)
    for p, g in zip(pi_params, torch.autograd.grad(pi_loss, pi_params)):  # the Qs stay fixed: tdmpc2's _detach_Qs
        p.grad = g
    torch.nn.utils.clip_grad_norm_(pi_params, args.grad_clip_norm)
    pi_optim.step()
    with torch.no_grad():
        for p, pt in zip(model._Qs.parameters(), model._target_Qs.parameters()):
            pt.lerp_(p, args.tau)
    stats.update(pi_loss=pi_loss.detach(), total_loss=total.detach(), pi_scale=scale.value[0].clone())
    return stats


def compact(history: list) -> list:
    """The updates' stats as one tensor per term, without a host sync (thousands of live 0-d tensors fragment a heap)."""
    return [{k: torch.cat([torch.atleast_1d(s[k]) for s in history]) for k in history[0]}]


def episode_means(history: list, n_updates: int, global_step: int, run_dir: Path) -> dict:
    """Mean of each logged term over an episode's updates, in one host sync; a non-finite term stops the run."""
    stacked = compact(history)[0]
    if bad := [k for k, v in stacked.items() if not torch.isfinite(v).all()]:
        term = next((k for k in bad if k.endswith("_loss") or k == "plsm_reg"), bad[0])  # PLSM: the PLSM term counts as a loss
        first = n_updates - len(stacked[term]) + int((~torch.isfinite(stacked[term])).nonzero()[0, 0])
        stop_nonfinite(term, first, global_step, run_dir)
    return {k: v.mean().item() for k, v in stacked.items()}


def crossed(step: int, span: int, freq: int) -> bool:
    """whether the last `span` env steps up to `step` passed a multiple of `freq`"""
    return step // freq > (step - span) // freq


def evaluate(model, env, args, device, global_step, plan_fn=plan, video_dir=None, progress=None, run_eta=None):
    """tdmpc2's OnlineTrainer.eval: --eval-episodes episodes planning in eval mode (no action noise). run_eta is the
    whole run's time left, printed beside the evaluation's own (None with --eval-only: the evaluation is the run)."""
    returns, start, E, N = [], time.time(), args.episode_length, args.eval_episodes
    for ep in range(N):
        obs, done, ret, mean, frames = env.reset(), False, 0.0, None, []
        while not done:
            action, mean, _ = plan_fn(model, torch.as_tensor(obs, device=device), mean, args, True)
            obs, reward, done = env.step(action.cpu().numpy())
            ret += reward
            if progress is not None and progress.due():
                left = eta(ep * E + env.t, N * E, start)
                print(f"  eval episode {ep + 1}/{N}, env step {env.t}/{E}, eval ETA {left}, run ETA {run_eta or left}")
            if video_dir is not None and ep == 0:
                frames.append(env.render())
        returns.append(ret)
        if frames:
            write_video(video_dir / f"eval_{global_step}.mp4", frames)
    print(
        f"eval global_step={global_step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} episodes"
    )
    return returns


def check_memory(args: Args, obs_dim: int, act_dim: int, device: torch.device) -> None:
    """Stop before building what will not fit (the model with its gradients and Adam, the replay buffer); on a CPU,
    warn where 10k env steps take over an hour: a decision's FLOPs at half the measured fp32 matmul rate (see docs)."""
    with torch.device("meta"):  # shapes only: no memory, no random draw
        n = {k: sum(p.numel() for p in m.parameters()) for k, m in WorldModel(obs_dim, act_dim, args).named_children()}
    floats = 4 * (sum(n.values()) - n["_target_Qs"]) + n["_target_Qs"]
    buffer = replay_capacity(args) * ((args.episode_length // args.action_repeat + 1) * (obs_dim + act_dim + 1))
    need, have = 4 * (floats + buffer), os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if device.type == "cuda":
        have = torch.cuda.get_device_properties(device).total_memory
    if need > have:
        fail(
            f"the model, its Adam state and the replay buffer need {need / 2**30:.1f} GiB, more than the {have / 2**30:.1f} "
            f"GiB of this {device.type}; lower {'--model-size' if floats > buffer else '--buffer-size'}"
        )
    if device.type != "cpu":
        return
    H, B, pi, rew, enc, q = args.horizon, args.batch_size, n["_pi"], n["_reward"], n["_encoder"], n["_Qs"] / args.num_q
    dyn = n["_dynamics"] + n.get("_query", 0)  # PLSM: the query's weights, beside the dynamics'
    # multiply-adds per decision, each network's weights once per sample; a backward pass costs about twice its forward
    plan_macs = args.num_pi_trajs * H * (pi + dyn) + args.iterations * args.num_samples * (H * (rew + dyn) + pi + 2 * q)
    update_macs = B * (3 * (enc + H * (dyn + rew + n["_Qs"])) + H * (enc + pi + 2 * q) + 3 * (H + 1) * (pi + 2 * q))
    x = torch.ones(512, 512)  # the shape of a size-5 plan's matmuls (512 samples x 512 units)
    flop_s = 2 * 512**3 / min(timeit.repeat(lambda: x @ x, number=1, repeat=5)) / 2  # about what plan and update reach
    if (hours := 10_000 / args.action_repeat * 2 * (plan_macs + update_macs) / flop_s / 3600) > 1:
        print(
            f"warning: 10k env steps will take about {hours:.1f} h on this CPU ({2 * (plan_macs + update_macs) / 1e9:.0f} "
            f"GFLOP of matmuls per decision at {flop_s / 1e9:.0f} GFLOP/s, half its measured fp32 matmul rate); a GPU, "
            "or a smaller --model-size, --num-samples or --batch-size, is faster"
        )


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
    if args.model_size not in MODEL_SIZE:  # the other checks need its dimensions
        fail(f"--model-size must be one of {', '.join(map(str, MODEL_SIZE))}, got {args.model_size}")
    a, E, AR, H, add = args, args.episode_length, args.action_repeat, args.horizon, problems.append
    if parse_env(a.env)[0] == "lqr":
        add(f"--env {a.env}: lqr's actions are unbounded and its episodes end early; pick another task")
    if E % AR or E // AR <= H:
        add(
            f"--episode-length {E} must be a multiple of --action-repeat {AR} and longer than --horizon {H} decisions "
            f"(at least {(H + 1) * AR})"
        )
    if not a.eval_only and a.learning_starts < E:
        add(
            f"--learning-starts {a.learning_starts} must cover one episode: at least --episode-length {E} (the first "
            "update samples from finished episodes)"
        )
    if not a.eval_only and a.total_timesteps <= a.learning_starts:
        add(
            f"--total-timesteps {a.total_timesteps} must be at least {a.learning_starts + 1}, above --learning-starts "
            f"{a.learning_starts} (the random steps before the first update)"
        )
    if a.buffer_size < E:
        add(f"--buffer-size {a.buffer_size} must hold one episode: at least --episode-length {E}")
    if a.latent_dim % a.simnorm_dim:
        near = [str(d) for d in ((a.latent_dim // a.simnorm_dim + k) * a.simnorm_dim for k in (0, 1)) if d > 0]
        add(f"--latent-dim {a.latent_dim} must be a multiple of --simnorm-dim {a.simnorm_dim} (e.g. {' or '.join(near)})")
    if a.num_pi_trajs >= a.num_samples:
        add(f"--num-pi-trajs {a.num_pi_trajs} must be below --num-samples {a.num_samples} (at most {a.num_samples - 1})")
    if a.num_elites > a.num_samples:
        add(f"--num-elites {a.num_elites} must be at most --num-samples {a.num_samples}")
    if a.min_std > a.max_std:
        add(f"--min-std {a.min_std} must be at most --max-std {a.max_std}")
    if a.log_std_min >= a.log_std_max:
        add(f"--log-std-min {a.log_std_min} must be below --log-std-max {a.log_std_max}")
    if a.vmin >= a.vmax:
        add(f"--vmin {a.vmin} must be below --vmax {a.vmax}")
    if a.resume and (a.run_dir is None or not os.path.isfile(Path(a.run_dir, "checkpoint.pt"))):
        add(f"--resume needs --run-dir holding a checkpoint.pt (none in {a.run_dir})")
    if not (a.resume or a.eval_only) and a.run_dir and os.path.isfile(Path(a.run_dir, "checkpoint.pt")):
        add(f"--run-dir {a.run_dir} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir")
    if a.eval_only and a.checkpoint is None:
        add("--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt")
    if a.track and importlib.util.find_spec("wandb") is None:
        add("--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')")
    if problems:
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


def training_state(args, nets: dict, buffer, envs, counters: tuple) -> dict:
    """What checkpoint.pt holds: the networks and optimisers, the replay buffer, every RNG and the COUNTERS."""
    state = {"args": asdict(args), "rng": rng_state(envs), **{k: v.state_dict() for k, v in nets.items()}}
    return {**state, "buffer": buffer.state_dict() if args.checkpoint_buffer else None, **dict(zip(COUNTERS, counters))}


def restore(ckpt: dict, path: Path, nets: dict, buffer, envs) -> list:
    """Load a checkpoint.pt into the run; returns its COUNTERS."""
    for k, net in nets.items():
        net.load_state_dict(ckpt[k])
    if ckpt["buffer"] is not None:
        buffer.load_state_dict(ckpt["buffer"])
    set_rng_state(ckpt["rng"], envs)
    print(f"resumed from {path} at global_step={ckpt['global_step']}")
    return [ckpt[k] for k in COUNTERS]


def rng_state(envs) -> dict:
    """python's, numpy's, torch's, cuda's and the envs' task RNGs (numpy's keys as tensors: weights_only loads them)"""
    np_states = [np.random.get_state()] + [e.env.task.random.get_state() for e in envs]
    saved = [[kind, torch.from_numpy(keys.copy()), *rest] for kind, keys, *rest in np_states]
    state = {"python": random.getstate(), "numpy": saved[0], "torch": torch.get_rng_state(), "envs": saved[1:]}
    return state | ({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {})


def set_rng_state(state: dict, envs) -> None:
    random.setstate(state["python"])
    torch.set_rng_state(state["torch"])
    for rng, (kind, keys, *rest) in zip([np.random, *(e.env.task.random for e in envs)], [state["numpy"], *state["envs"]]):
        rng.set_state((kind, keys.numpy(), *rest))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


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


def start_run(args: Args, run_dir: Path, resumed: dict | None) -> SummaryWriter:
    """The run dir (or one line saying why not), the Ctrl-C / SIGTERM handlers, wandb with --track, and TensorBoard,
    which on a resume drops what the stopped run logged after its checkpoint."""
    make_run_dir(run_dir)
    stop_on_signals(run_dir, args.eval_only)
    if args.track:
        import wandb

        run = {"config": vars(args), "name": run_dir.name, "sync_tensorboard": True, "save_code": True}
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, **run)
    writer = SummaryWriter(str(run_dir), purge_step=resumed["global_step"] + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    return writer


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


def hms(seconds: float | None) -> str:
    s = int(max(seconds, 0)) if seconds is not None and math.isfinite(seconds) else None
    return "?" if s is None else f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def eta(done: float, total: float, since: float) -> str:
    """the time left for `total` at the rate of `done` since `since` (a time.time()), as h:mm:ss"""
    return hms((total - done) * (time.time() - since) / done if done > 0 else None)


def run_eta(args: Args, global_step: int, plan_since: tuple | None, update_s: float | None, burst_s: float = 0.0) -> str:
    """The run's time left: at the planned decisions' rate in this process, or else an update's time x 2 per decision"""
    if plan_since is not None and global_step > plan_since[0]:
        return eta(global_step - plan_since[0], args.total_timesteps - plan_since[0], plan_since[1])
    planned = args.total_timesteps - max(global_step, args.learning_starts)
    return hms(None if update_s is None else burst_s + planned / args.action_repeat * 2 * update_s)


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


def write_video(path: Path, frames: list) -> None:
    import cv2  # opencv-python-headless, a project dependency; imported only when --capture-video is set

    path.parent.mkdir(parents=True, exist_ok=True)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, frames[0].shape[1::-1])
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()


def plot_curve(path: Path, curve: list, title: str) -> None:
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, nothing to close

    fig = Figure(figsize=(5, 3.5), layout="tight")
    ax = fig.subplots()
    ax.plot(*zip(*curve), marker="o")
    ax.set(xlabel="env steps", ylabel=f"eval return (mean of {title})")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    args = tyro.cli(Args)
    os.environ.setdefault("MUJOCO_GL", "egl" if args.capture_video else "disable")  # before dm_control is imported
    sys.stdout.reconfigure(line_buffering=True)  # progress lines show at once, also in a log file
    if args.eval_only and args.checkpoint:  # the model's shape and the planner's settings come from the file
        saved = read_checkpoint(args.checkpoint, "--checkpoint", ("args", "model", "global_step"))
        args = replace(args, **{k: v for k, v in saved["args"].items() if k not in EVAL_FROM_CLI})
    args = resolve_defaults(args)
    check_args(args)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    domain, task = parse_env(args.env)
    AR, ep_len = args.action_repeat, args.episode_length // args.action_repeat  # ep_len in decisions
    env = DMCEnv(domain, task, args.seed, AR, args.episode_length)
    eval_env = DMCEnv(domain, task, args.seed + 10_000, AR, args.episode_length)  # a separate env for evaluation
    args.iterations = args.iterations or 6 + 2 * int(env.action_dim >= 20)  # tdmpc2's heuristic for large action spaces
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    resumed = None
    if args.resume:  # check_args found run_dir/checkpoint.pt
        resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", ("args", "model", "optim", "rng", "global_step"))
        check_resume(resumed["args"], args)
    if not args.eval_only:  # before the run dir exists, so that a run that will not fit leaves nothing behind
        check_memory(args, env.obs_dim, env.action_dim, device)
    writer = start_run(args, run_dir, resumed)

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    machine_info = machine(device, args.bf16)

    model = WorldModel(env.obs_dim, env.action_dim, args).to(device)
    scale = RunningScale(args.tau).to(device)
    plan_fn, loss_fn = plan, model_loss
    if args.compile:  # the loops of small matmuls and element-wise ops (Mish, SimNorm, two-hot) that inductor can fuse
        plan_fn, loss_fn = functools.partial(plan, value_fn=torch.compile(estimate_value)), torch.compile(model_loss)
    n_params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("_target_Qs"))
    shapes = f"obs {env.obs_dim}, actions {env.action_dim}, action repeat {AR}, discount {args.discount:.4f}"
    name = "TD-MPC2 + PLSM" if args.plsm else "TD-MPC2"  # PLSM: the run's name
    print(f"{name} on {args.env}: {shapes}, {n_params / 1e6:.2f}M parameters, device {device}, run dir {run_dir}")
    global_step, n_updates, skipped, eval_curve, returns, wall_before = 0, 0, 0, [], [], 0.0
    if args.eval_only:
        model.load_state_dict(saved["model"])
        global_step = saved["global_step"]
    else:
        optim, pi_optim = make_optimizers(model, args)
        nets = {"model": model, "scale": scale, "optim": optim, "pi_optim": pi_optim}
        buffer = ReplayBuffer(replay_capacity(args), ep_len, env.obs_dim, env.action_dim, args.horizon, device)
        if resumed:
            counters = restore(resumed, run_dir / "checkpoint.pt", nets, buffer, (env, eval_env))
            global_step, n_updates, skipped, eval_curve, returns, wall_before = counters
    video_dir = run_dir / "videos" if args.capture_video else None
    start_time, progress, step_base = time.time(), Progress(args.progress_interval), global_step
    seed_steps, plan_since, update_s = args.learning_starts // AR, None, None  # seed_steps in decisions; the ETA's rates
    while not args.eval_only and global_step < args.total_timesteps:
        # ALGO LOGIC: one episode; from decision seed_steps on, one update per decision (tdmpc2's OnlineTrainer)
        obs = torch.as_tensor(env.reset(), device=device)
        ep_obs, ep_act, ep_rew, plan_stats, history, mean, done = [obs], [], [], [], [], None, False
        while not done:
            i = global_step // AR  # the decision's index in the run
            if i > seed_steps:
                plan_since = plan_since or (global_step, time.time())
                action, mean, stats = plan_fn(model, obs, mean, args, False)
                plan_stats.append(stats)
            else:
                action = torch.empty(env.action_dim, device=device).uniform_(-1, 1)
            next_obs, reward, done = env.step(action.cpu().numpy())
            obs = torch.as_tensor(next_obs, device=device)
            ep_obs.append(obs)
            ep_act.append(action)
            ep_rew.append(reward)
            global_step += AR
            num_updates, burst_start = seed_steps if i == seed_steps else int(i > seed_steps), time.time()
            for k in range(num_updates):  # at seed_steps, one update per seed decision (tdmpc2's pretraining)
                stats = update(model, optim, pi_optim, scale, buffer, args, loss_fn)
                n_updates += 1
                if stats is None:
                    skipped += 1
                    writer.add_scalar("charts/skipped_updates", skipped, global_step)
                    continue
                history = compact(history + [stats]) if len(history) >= 50 else history + [stats]
                if num_updates > 1:  # the end of seeding's burst of updates takes minutes on a CPU
                    update_s = (time.time() - burst_start) / (k + 1)
                    if progress.due(force=k + 1 == num_updates):
                        left = (num_updates - k - 1) * update_s
                        done_of = f"pretraining updates {k + 1}/{num_updates} at global_step={global_step}"
                        run_left = run_eta(args, global_step, plan_since, update_s, left)
                        print(
                            f"{done_of}, {1 / update_s:.1f} updates/s, ETA {hms(left)} for these updates, run ETA {run_left}"
                        )
            if progress.due():
                seeding = eta(global_step - step_base, args.learning_starts - step_base, start_time)
                phase = f"seeding ETA {seeding}, " if i < seed_steps else ""
                sps = int((global_step - step_base) / (time.time() - start_time))
                print(
                    f"global_step={global_step}, SPS={sps}, {phase}run ETA {run_eta(args, global_step, plan_since, update_s)}"
                )
        if len(ep_act) != ep_len:  # an --episode-length past the task's time limit
            fail(
                f"an episode of {args.env} ended after {env.t} env steps, before --episode-length {args.episode_length}; "
                "the replay needs episodes of one fixed length"
            )
        buffer.add(torch.stack(ep_obs), torch.stack(ep_act), torch.tensor(ep_rew, device=device))
        ret, sps = float(sum(ep_rew)), int((global_step - step_base) / (time.time() - start_time))
        writer.add_scalar("charts/episodic_return", ret, global_step)
        writer.add_scalar("charts/episodic_length", args.episode_length, global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        means = episode_means(history, n_updates, global_step, run_dir) if history else {}
        means |= {k: torch.stack([s[k] for s in plan_stats]).mean().item() for k in (plan_stats[0] if plan_stats else ())}
        for k, v in means.items():
            tag = "losses" if k.endswith("_loss") or k == "plsm_reg" else "stats"  # PLSM: its term under losses/
            writer.add_scalar(f"{tag}/{k}", v, global_step)
        left, end = run_eta(args, global_step, plan_since, update_s), global_step >= args.total_timesteps
        if progress.due(force=end):
            print(f"global_step={global_step}, episodic_return={ret:.1f}, SPS={sps}, updates={n_updates}, run ETA {left}")

        # evaluate every --eval-freq env steps and at the end; checkpoint every --checkpoint-freq env steps
        if end or crossed(global_step, args.episode_length, args.eval_freq):
            returns = evaluate(model, eval_env, args, device, global_step, plan_fn, video_dir, progress, left)
            eval_curve.append([global_step, float(np.mean(returns))])
            writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
        if args.checkpoint_freq and not end and crossed(global_step, args.episode_length, args.checkpoint_freq):
            if bad := first_nonfinite({"model": model}):  # never a checkpoint of a broken model
                stop_nonfinite(bad, n_updates, global_step, run_dir)
            t0, wall_time = time.time(), wall_before + time.time() - start_time
            counters = (global_step, n_updates, skipped, eval_curve, returns, wall_time)
            save_checkpoint(run_dir / "checkpoint.pt", training_state(args, nets, buffer, (env, eval_env), counters))
            writer.add_scalar("charts/checkpoint_write_s", time.time() - t0, global_step)
    if args.eval_only:
        returns = evaluate(model, eval_env, args, device, global_step, plan_fn, video_dir, progress)
        eval_curve = [[global_step, float(np.mean(returns))]]
    elif args.save_model:
        save_checkpoint(run_dir / "model.pt", {"args": asdict(args), "model": model.state_dict(), "global_step": global_step})
        print(f"model saved to {run_dir / 'model.pt'}")

    train_time = time.time() - start_time
    summary = {"script": SCRIPT, "env": args.env, "seed": args.seed, "plsm": args.plsm, "beta": args.beta}
    summary |= {"global_step": global_step, "wall_time_s": wall_before + train_time, "args": asdict(args)}
    summary |= {"sps": 0.0 if args.eval_only else (global_step - step_base) / train_time, "machine": machine_info}
    summary |= {"eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns))}
    summary |= {"eval_returns": [float(r) for r in returns], "eval_curve": eval_curve, "skipped_updates": skipped}
    write_json(run_dir / "summary.json", summary)
    plot_curve(run_dir / "eval_curve.png", eval_curve, f"{args.eval_episodes} episodes, {args.env}")
    print(f"wrote {run_dir / 'summary.json'} and {run_dir / 'eval_curve.png'}")
    writer.close()
    if args.track:
        sys.modules["wandb"].finish()  # start_run imported it
