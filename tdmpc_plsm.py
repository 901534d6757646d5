# docs and experiment results can be found at docs/tdmpc_plsm.md
"""TD-MPC (Hansen et al. 2022, v1) with Parsimonious Latent Space Model dynamics: Saanum, Dayan & Schulz (2024), Sec. 3.1.

PLSM:    z = e(s),  h = f(z, a),  z' = z + d(h, a),  r = R(z, a),  loss += beta * ||h||^2   (App. J.4)
TD-MPC:  z = e(s),  z' = d(z, a),  r = R(z, a)                                             (--no-plsm, the original)
Trained from flattened DeepMind Control states; actions come from MPPI planning in the latent space (TOLD model).
The networks are tdmpc's own (src/algorithm/tdmpc.py, helper.py), under its names.
"""

import copy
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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch and both environments)"""
    torch_deterministic: bool = True
    """if toggled, sets `torch.backends.cudnn.deterministic=True` (GPU runs stay nondeterministic: see docs)"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "plsm"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """record the first episode of every evaluation to {run_dir}/videos/ (renders through MUJOCO_GL, default egl)"""
    run_dir: str | None = None
    """where outputs go; default runs/{env}__{exp_name}__{seed}__{unix_time}"""
    save_model: bool = False
    """save the TOLD model to {run_dir}/model.pt at the end"""
    eval_only: bool = False
    """only evaluate --checkpoint, planning with its settings (only the run-control flags come from the command line)"""
    checkpoint: str | None = None
    """a model.pt (or a run's checkpoint.pt) to evaluate with --eval-only"""
    checkpoint_freq: int = 5000
    """write the whole training state to {run_dir}/checkpoint.pt every N env steps, at an episode's end (0: never)"""
    checkpoint_buffer: bool = True
    """keep the replay buffer in checkpoint.pt (without it a resumed run no longer matches an uninterrupted one)"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt (on CPU the same seed then gives the same numbers)"""
    skip_nonfinite: bool = False
    """skip an update whose loss is not finite (charts/skipped_updates) instead of stopping; a host sync per update"""
    compile: bool = False
    """torch.compile the model's forward passes (plan and update); pays off on a GPU"""
    bf16: bool = False
    """autocast the matmuls to bfloat16; weights, Adam, losses, targets, priorities and MPPI scores stay fp32"""
    progress_interval: float = 10.0
    """seconds between progress lines on the terminal (training, seeding updates, evaluation); 0 prints them all"""

    # Environment arguments
    env: str = "acrobot-swingup"
    """the DeepMind Control task, DOMAIN-TASK (e.g. finger-turn_hard, cup-catch, quadruped-walk)"""
    action_repeat: int | None = None
    """env steps per agent decision; default tdmpc's: 2 for finger, walker, humanoid and dog, 8 for cartpole, else 4"""
    episode_length: int = 1000
    """env steps per episode (DMC's 1000)"""
    total_timesteps: int = 1_000_000
    """env steps of training (the paper: 1M)"""
    learning_starts: int | None = None
    """env steps of uniform random actions before the first update; default 5000 x action repeat (tdmpc's seed steps)"""
    eval_freq: int = 20_000
    """evaluate every N env steps (and at the end)"""
    eval_episodes: int = 15
    """episodes per evaluation (the paper: 15; tdmpc: 10)"""
    buffer_size: int | None = None
    """replay capacity in env steps; default 1M agent steps (1M x action repeat env steps), as tdmpc"""

    # Algorithm specific arguments (tdmpc:cfgs/default.yaml)
    batch_size: int | None = None
    """the batch size; default 512 (2048 for dog)"""
    learning_rate: float | None = None
    """Adam's learning rate for the model and the policy; default 1e-3 (3e-4 for dog)"""
    latent_dim: int | None = None
    """|z|; default 50 (100 for humanoid and dog)"""
    mlp_dim: int = 512
    """hidden units of the dynamics, reward, query, policy and Q networks"""
    enc_dim: int = 256
    """hidden units of the state encoder"""
    horizon: int = 5
    """planning and training horizon H"""
    iterations: int | None = None
    """MPPI iterations per plan; default 6 (12 for humanoid, 8 for dog)"""
    num_samples: int = 512
    """Gaussian action sequences per MPPI iteration"""
    num_elites: int = 64
    """elite sequences that refit the sampling distribution"""
    mixture_coef: float = 0.05
    """policy trajectories as a fraction of --num-samples (int(0.05 * 512) = 25)"""
    temperature: float = 0.5
    """MPPI temperature of the elite scores"""
    momentum: float = 0.1
    """weight of the previous iteration's mean"""
    min_std: float = 0.05
    """end of the std schedule and the policy's sampling std in planning, TD targets and the policy loss"""
    std_schedule_steps: int = 25_000
    """agent steps over which the std floor goes 0.5 -> --min-std and the horizon 1 -> --horizon"""
    discount: float = 0.99
    """the discount factor gamma"""
    rho: float = 0.5
    """weight rho^t of the t-th step's losses"""
    consistency_coef: float = 2.0
    """weight of the latent consistency loss"""
    reward_coef: float = 0.5
    """weight of the reward loss"""
    value_coef: float = 0.1
    """weight of the TD value loss"""
    grad_clip_norm: float = 10.0
    """gradient norm clip of the model and policy updates"""
    tau: float = 0.01
    """target network EMA rate"""
    update_freq: int = 2
    """update the target network every N updates"""
    per_alpha: float = 0.6
    """prioritized replay's priority exponent"""
    per_beta: float = 0.4
    """prioritized replay's importance-weight exponent (fixed, as tdmpc)"""

    # PLSM specific arguments
    plsm: bool = True  # PLSM: the switch
    """PLSM dynamics z' = z + d(f(z, a), a) with beta * ||h||^2; --no-plsm is TD-MPC's absolute z' = d(z, a)"""
    beta: float | None = None  # PLSM: the regulariser's weight
    """weight of the PLSM regulariser beta * ||h||^2; default 0.1, and 0.001 for humanoid (the paper's choices)"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/tdmpc_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294957295]",  # numpy seeds are < 2^32, and the eval env's seed adds 10000
    "momentum": "[0, 1)",  # 1 would never move the sampling mean
    "min_std": "(0, 2]",  # the planner clamps its std to [floor, 2]
    "beta": "[0, inf)",  # PLSM: the regulariser's range
    "checkpoint_freq": "[0, inf)", "progress_interval": "[0, inf)", "action_repeat": "[1, inf)",
    "episode_length": "[1, inf)", "total_timesteps": "[1, inf)", "learning_starts": "[0, inf)", "eval_freq": "[1, inf)",
    "eval_episodes": "[1, inf)", "buffer_size": "[1, inf)", "batch_size": "[1, inf)", "learning_rate": "(0, inf)",
    "latent_dim": "[1, inf)", "mlp_dim": "[1, inf)", "enc_dim": "[1, inf)", "horizon": "[1, inf)",
    "iterations": "[1, inf)", "num_samples": "[1, inf)", "num_elites": "[1, inf)", "mixture_coef": "[0, 1]",
    "temperature": "(0, inf)", "std_schedule_steps": "[1, inf)", "discount": "(0, 1]", "rho": "(0, 1]",
    "consistency_coef": "[0, inf)", "reward_coef": "[0, inf)", "value_coef": "[0, inf)", "grad_clip_norm": "(0, inf)",
    "tau": "(0, 1]", "update_freq": "[1, inf)", "per_alpha": "[0, 1]", "per_beta": "[0, 1]",
}  # fmt: skip

# tdmpc:cfgs/tasks/*.yaml (every other domain uses tasks/default.yaml: action repeat 4) and the paper's humanoid beta
TASK_DEFAULTS = {
    "cartpole": {"action_repeat": 8}, "finger": {"action_repeat": 2}, "walker": {"action_repeat": 2},
    "humanoid": {"action_repeat": 2, "latent_dim": 100, "iterations": 12, "beta": 1e-3},  # PLSM: the paper's beta here
    "dog": {"action_repeat": 2, "latent_dim": 100, "iterations": 8, "batch_size": 2048, "learning_rate": 3e-4},
}  # fmt: skip
BASE_DEFAULTS = {"action_repeat": 4, "latent_dim": 50, "iterations": 6, "batch_size": 512, "learning_rate": 1e-3}
BASE_DEFAULTS["beta"] = 0.1  # PLSM: the paper's beta for TD-MPC
# what --eval-only reads from the command line; everything else comes from the checkpoint, so it plans as the run did
EVAL_FROM_CLI = ("exp_name seed torch_deterministic cuda track wandb_project_name wandb_entity capture_video run_dir "
                 "save_model eval_only checkpoint checkpoint_freq checkpoint_buffer resume skip_nonfinite compile "
                 "episode_length eval_episodes progress_interval").split()  # fmt: skip
# arguments a resumed run may change; any other difference is refused, since it would change the run
RESUME_MAY_CHANGE = ("total_timesteps checkpoint_freq checkpoint_buffer resume run_dir track wandb_project_name wandb_entity "
                     "save_model capture_video cuda compile progress_interval").split()  # fmt: skip
COUNTERS = ("global_step", "n_updates", "skipped", "eval_curve", "eval_returns", "std_floor", "train_time")  # checkpoint.pt's


def resolve_defaults(args: Args) -> Args:
    """Fill the per-task defaults, so that saved arguments record concrete values."""
    domain, _ = parse_env(args.env)
    for k, v in {**BASE_DEFAULTS, **TASK_DEFAULTS.get(domain, {})}.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.learning_starts = 5000 * args.action_repeat if args.learning_starts is None else args.learning_starts
    args.buffer_size = 1_000_000 * args.action_repeat if args.buffer_size is None else args.buffer_size
    return args


def replay_capacity(args: Args) -> int:
    """whole episodes the replay buffer holds"""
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
    """A dm_control task as tdmpc's env.py builds it: flat float32 states, action repeat summing rewards, and a fixed
    episode length. Actions go to MuJoCo unclamped (it clamps ctrl), as tdmpc stores its noisy plans."""

    def __init__(self, domain: str, task: str, seed: int, action_repeat: int, episode_length: int):
        from dm_control import suite

        self.env = suite.load(domain, task, task_kwargs={"random": seed}, visualize_reward=False)
        self.action_repeat, self.episode_length, self.t = action_repeat, episode_length, 0
        self.camera_id = 2 if domain == "quadruped" else 0  # drqv2 / tdmpc's camera choice
        spec = self.env.action_spec()
        if not (np.all(spec.minimum == -1) and np.all(spec.maximum == 1)):
            fail(f"{domain}-{task}'s actions are not in [-1, 1], where TD-MPC's tanh policy acts")
        self.action_dim = spec.shape[0]
        self.obs_dim = sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values())
        self.random = self.env.task.random  # what reset() draws from: its state is checkpointed, so a resume is exact

    def _flat(self, time_step) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in time_step.observation.values()])

    def reset(self) -> np.ndarray:
        self.t = 0
        return self._flat(self.env.reset())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        reward = 0.0
        for _ in range(self.action_repeat):
            time_step = self.env.step(action)
            reward += time_step.reward or 0.0
            self.t += 1
            if time_step.last():
                break
        # DMC never terminates: an episode only ends at the time limit, and TD targets bootstrap through it (tdmpc)
        return self._flat(time_step), float(reward), time_step.last() or self.t >= self.episode_length

    def render(self, size: int = 256) -> np.ndarray:
        return self.env.physics.render(size, size, camera_id=self.camera_id)


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    return start + (end - start) * min(max(step / duration, 0.0), 1.0)


class ReplayBuffer:
    """tdmpc's helper.ReplayBuffer, kept on the training device: whole fixed-length episodes with prioritized sampling
    of windows of horizon + 1 steps. The last `horizon` steps of every episode get priority 0, so that no window crosses
    an episode end; each episode keeps its ep_len + 1 observations. Sampling stays on the device (tdmpc copies every
    priority to the host each update)."""

    def __init__(self, capacity_episodes, ep_len, obs_dim, act_dim, horizon, alpha, beta, device):
        n = capacity_episodes * ep_len
        self.capacity, self.ep_len, self.horizon, self.alpha, self.beta = capacity_episodes, ep_len, horizon, alpha, beta
        self.obs = torch.zeros(capacity_episodes, ep_len + 1, obs_dim, device=device)
        self.action = torch.zeros(n, act_dim, device=device)
        self.reward = torch.zeros(n, device=device)
        self.priority = torch.zeros(n, device=device)
        self.episodes = 0  # added so far; the ring overwrites the oldest episode
        self.offsets = torch.arange(horizon + 1, device=device)[:, None]

    def add(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> None:
        """obs (ep_len + 1, obs_dim), action (ep_len, act_dim), reward (ep_len,)"""
        e, L = self.episodes % self.capacity, self.ep_len
        new = self.priority.max() if self.episodes else torch.ones((), device=self.priority.device)  # new = max priority
        self.obs[e] = obs
        self.action[e * L : (e + 1) * L] = action
        self.reward[e * L : (e + 1) * L] = reward
        self.priority[e * L : (e + 1) * L - self.horizon] = new
        self.priority[(e + 1) * L - self.horizon : (e + 1) * L] = 0  # windows never cross an episode end
        self.episodes += 1

    def sample(self, batch_size: int):
        """obs (B, obs), next_obs (H+1, B, obs), action (H+1, B, act), reward (H+1, B, 1), idxs, importance weights (B,)"""
        full = self.episodes >= self.capacity
        n = min(self.episodes, self.capacity) * self.ep_len
        # zero stays zero at any alpha (0 ** 0 is 1): the episode tails must never start a window, even at --per-alpha 0
        p = torch.where(self.priority[:n] > 0, self.priority[:n] ** self.alpha, 0.0)
        idxs = torch.multinomial(p, batch_size, replacement=not full)  # as tdmpc: without replacement once full
        weights = (n * p[idxs] / p.sum()) ** (-self.beta)
        weights = weights / weights.max()  # tdmpc normalises by the batch's largest weight
        win, e, t = idxs + self.offsets, idxs // self.ep_len, idxs % self.ep_len  # (H+1, B) steps, all in episode e
        next_obs = self.obs[e, t + 1 + self.offsets]
        return self.obs[e, t], next_obs, self.action[win], self.reward[win].unsqueeze(-1), idxs, weights

    def update_priorities(self, idxs: torch.Tensor, priority: torch.Tensor) -> None:
        self.priority[idxs] = priority.clamp(max=1e4) + 1e-6

    def state_dict(self) -> dict:
        e = min(self.episodes, self.capacity)  # only what was filled
        state = {k: getattr(self, k)[: e * self.ep_len].cpu() for k in ("action", "reward", "priority")}
        return {"episodes": self.episodes, "obs": self.obs[:e].cpu(), **state}

    def load_state_dict(self, state: dict) -> None:
        self.episodes = state["episodes"]
        for k in ("obs", "action", "reward", "priority"):
            getattr(self, k)[: len(state[k])] = state[k].to(self.obs.device)


# ALGO LOGIC: initialize agent here: tdmpc's helper.enc / mlp / q / orthogonal_init and TOLD, under tdmpc's names
def mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, out))


def q(inp: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.LayerNorm(hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 1)
    )


def orthogonal_init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)


class TOLD(nn.Module):
    """tdmpc's TOLD model for states: encoder h, dynamics, reward R, policy pi and twin Q."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        L, M = args.latent_dim, args.mlp_dim
        self.plsm = args.plsm  # PLSM: the switch
        self._encoder = nn.Sequential(nn.Linear(obs_dim, args.enc_dim), nn.ELU(), nn.Linear(args.enc_dim, L))
        if args.plsm:  # PLSM: the query network
            self._query = mlp(L + act_dim, M, L)  # PLSM: f(z, a), |h| = |z|, the size of TD-MPC's dynamics network
        self._dynamics = mlp(L + act_dim, M, L)  # TD-MPC: d(z, a); with PLSM: d(h, a)
        self._reward = mlp(L + act_dim, M, 1)
        self._pi = mlp(L, M, act_dim)
        self._Q1, self._Q2 = q(L + act_dim, M), q(L + act_dim, M)
        self.apply(orthogonal_init)
        for m in (self._reward, self._Q1, self._Q2):  # tdmpc zeroes their last layers
            nn.init.zeros_(m[-1].weight)
            nn.init.zeros_(m[-1].bias)

    # every output comes back in its input's dtype (a no-op without --bf16), so only the matmuls run in bfloat16
    def h(self, obs: torch.Tensor) -> torch.Tensor:
        return self._encoder(obs).to(obs.dtype)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(z', reward, h): the one place that PLSM changes. h is None for TD-MPC."""
        x = torch.cat([z, a], dim=-1)
        reward = self._reward(x).to(z.dtype)
        if not self.plsm:  # PLSM: TD-MPC's absolute z' = d(z, a) below
            return self._dynamics(x).to(z.dtype), reward, None
        h = self._query(x).to(z.dtype)  # PLSM: the query h = f(z, a)
        return z + self._dynamics(torch.cat([h, a], dim=-1)).to(z.dtype), reward, h  # PLSM: z' = z + d(h, a)

    def pi(self, z: torch.Tensor, std: float = 0.0) -> torch.Tensor:
        """tanh policy; with std > 0 tdmpc's TruncatedNormal.sample(clip=0.3): noise clipped to +-0.3, the action clamped
        to (-1, 1) with a straight-through gradient."""
        mu = torch.tanh(self._pi(z).to(z.dtype))
        if std <= 0:
            return mu
        x = mu + (torch.randn_like(mu) * std).clamp(-0.3, 0.3)
        return x - x.detach() + x.detach().clamp(-1 + 1e-6, 1 - 1e-6)

    def Q(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(N, 2): Q1 and Q2"""
        x = torch.cat([z, a], dim=-1)
        return torch.cat([self._Q1(x), self._Q2(x)], dim=-1).to(z.dtype)


def check_memory(args: Args, obs_dim: int, act_dim: int, device: torch.device) -> None:
    """Stop before building what will not fit: the parameters with their gradients, Adam's moments and the target, and
    the replay buffer, against the memory of the machine (of the GPU on a GPU)."""
    with torch.device("meta"):  # shapes only: no memory, no random draw
        params = sum(p.numel() for p in TOLD(obs_dim, act_dim, args).parameters())
    episodes = replay_capacity(args)
    need = 4 * (5 * params + episodes * (args.episode_length // args.action_repeat * (obs_dim + act_dim + 2) + obs_dim))
    cpu = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if device.type == "cpu" else 0
    if need > (have := cpu or torch.cuda.get_device_properties(device).total_memory):
        fail(
            f"the model and the replay buffer need {need / 2**30:.1f} GiB, more than the {have / 2**30:.1f} GiB of this "
            f"{device.type}; lower --buffer-size (or the model's size)"
        )


def autocast(args: Args, device: torch.device) -> torch.autocast:
    """--bf16: TOLD's matmuls in bfloat16 under autocast; its outputs come back in fp32 (TOLD's methods cast them)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


def model_loss(model: TOLD, target: TOLD, batch, args: Args):
    """tdmpc's TDMPC.update loss: (weighted loss, priorities, logged means, detached latents, per-sample terms and TD
    targets). The TD targets, target latents and online Qs of all H steps are one batch each: tdmpc's values, in bigger
    matmuls than its step-by-step loop."""
    obs, next_obs, action, reward, _, weights = batch
    H, B = args.horizon, len(obs)
    z = model.h(obs)
    zs, rewards, hs = [z], [], []  # PLSM: hs, the rollout's queries
    for t in range(H):
        z, r, h = model.next(z, action[t])  # PLSM: h, the query (None for TD-MPC)
        zs.append(z)
        rewards.append(r)
        hs.append(h)  # PLSM: the query of step t
    with torch.no_grad():
        nobs = next_obs[:H].flatten(0, 1)
        next_z = target.h(nobs).view(H, B, -1)  # consistency against the target encoder
        z_online = model.h(nobs)  # TD target: online encoder and policy, target Q; no done mask (DMC never ends)
        q_next = target.Q(z_online, model.pi(z_online, args.min_std)).min(-1).values.view(H, B, 1)
        td = reward[:H] + args.discount * q_next
    q = model.Q(torch.stack(zs[:-1]).flatten(0, 1), action[:H].flatten(0, 1)).view(H, B, 2)
    rho = (args.rho ** torch.arange(H, device=obs.device, dtype=obs.dtype))[:, None, None]
    terms = {
        "consistency_loss": (rho * (torch.stack(zs[1:]) - next_z).pow(2).mean(-1, keepdim=True)).sum(0),
        "reward_loss": (rho * (torch.stack(rewards) - reward[:H]).pow(2)).sum(0),
        "value_loss": (rho * (q - td).pow(2).sum(-1, keepdim=True)).sum(0),
    }
    priority = (rho * (q - td).abs().sum(-1, keepdim=True)).sum(0).detach()
    total = (
        args.consistency_coef * terms["consistency_loss"].clamp(max=1e4)
        + args.reward_coef * terms["reward_loss"].clamp(max=1e4)
        + args.value_coef * terms["value_loss"].clamp(max=1e4)
    )
    if args.plsm:  # PLSM: the bottleneck on the query
        terms["plsm_reg"] = (rho * torch.stack(hs).pow(2).sum(-1, keepdim=True)).sum(0)  # PLSM: ||h||^2 per step
        total = total + args.beta * terms["plsm_reg"].clamp(max=1e4)  # PLSM: same rho, PER weights and 1/H as the rest
    weighted = (total[:, 0] * weights).mean()  # per-sample importance weights (see docs: tdmpc's published runs had none)
    stats = {k: v.detach().mean() * (args.beta if k == "plsm_reg" else 1) for k, v in terms.items()}  # PLSM: as added
    stats["z_norm"] = zs[0].detach().norm(dim=-1).mean()
    if args.plsm:  # PLSM: log the query's size
        stats["h_norm"] = hs[0].detach().norm(dim=-1).mean()  # PLSM: how much state the query still carries
    return weighted, priority, stats, torch.stack(zs).detach(), {**terms, "total": total, "td_target": td}


def policy_loss(model: TOLD, zs: torch.Tensor, args: Args) -> torch.Tensor:
    """tdmpc's update_pi: -sum_t rho^t mean min(Q1, Q2)(z_t, pi(z_t)) over the detached latents z_0..z_H."""
    H1, B, _ = zs.shape
    z = zs.flatten(0, 1)
    q = model.Q(z, model.pi(z, args.min_std)).min(-1).values.view(H1, B).mean(1)
    return -(q * args.rho ** torch.arange(H1, device=zs.device, dtype=zs.dtype)).sum()


def make_optimizers(model: TOLD, args: Args) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """tdmpc's two Adams (its defaults but the learning rate, fused: one kernel), the model's and the policy's."""
    optim = torch.optim.Adam(model.parameters(), lr=args.learning_rate, fused=True)
    return optim, torch.optim.Adam(model._pi.parameters(), lr=args.learning_rate, fused=True)


def update(model, target, optim, pi_optim, buffer, args: Args, n_updates: int, loss_fn=model_loss):
    """One TD-MPC update: the model step, priorities, the policy step with Q frozen, and the target EMA every
    --update-freq updates. Returns the stats as tensors (no host sync unless --skip-nonfinite)."""
    batch = buffer.sample(args.batch_size)
    with autocast(args, batch[0].device):
        weighted, priority, stats, zs, _ = loss_fn(model, target, batch, args)
    if args.skip_nonfinite and not torch.isfinite(weighted):
        return None
    optim.zero_grad(set_to_none=True)
    (weighted / args.horizon).backward()  # tdmpc's 1/H gradient hook
    stats["grad_norm"] = nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip_norm)
    optim.step()
    buffer.update_priorities(batch[4], priority[:, 0])

    pi_params = list(model._pi.parameters())
    with autocast(args, zs.device):
        pi_loss = policy_loss(model, zs, args)
    for p, g in zip(pi_params, torch.autograd.grad(pi_loss, pi_params)):  # gradients reach pi alone: Q stays frozen
        p.grad = g
    nn.utils.clip_grad_norm_(pi_params, args.grad_clip_norm)
    pi_optim.step()
    if n_updates % args.update_freq == 0:
        with torch.no_grad():
            for p, pt in zip(model.parameters(), target.parameters()):
                pt.lerp_(p, args.tau)
    stats["pi_loss"], stats["total_loss"] = pi_loss.detach(), weighted.detach()
    return stats


def compact(history: list) -> list:
    """The updates' stats as one tensor per term, without a host sync (the loop compacts every 50 updates: thousands of
    live 0-d tensors fragment a CPU heap)."""
    return [{k: torch.cat([torch.atleast_1d(s[k]) for s in history]) for k in history[0]}]


def episode_means(history: list, n_updates: int, global_step: int, run_dir: Path) -> dict:
    """Mean of each logged term over an episode's updates, in one host sync; a non-finite term stops the run."""
    stacked = compact(history)[0]
    if bad := [k for k, v in stacked.items() if not v.isfinite().all()]:
        term = next((k for k in bad if k.endswith("_loss") or k == "plsm_reg"), bad[0])
        first = n_updates - len(stacked[term]) + int((~stacked[term].isfinite()).nonzero()[0, 0])
        stop_nonfinite(term, first, global_step, run_dir)
    return {k: v.mean().item() for k, v in stacked.items()}


@torch.no_grad()
def estimate_value(model: TOLD, z: torch.Tensor, actions: torch.Tensor, args: Args) -> torch.Tensor:
    """sum_t gamma^t R(z_t, a_t) + gamma^H min(Q1, Q2)(z_H, pi(z_H)) for every sequence: (N,)"""
    G, discount = 0.0, 1.0
    for t in range(len(actions)):
        z, reward, _ = model.next(z, actions[t])
        G = G + discount * reward[:, 0]
        discount *= args.discount
    return G + discount * model.Q(z, model.pi(z, args.min_std)).min(-1).values


@torch.no_grad()
def plan(model, obs, prev_mean, horizon: int, std_floor: float, args: Args, explore: bool, value_fn=estimate_value):
    """tdmpc's TDMPC.plan: MPPI over Gaussian sequences plus policy trajectories. Returns (action, mean for the next
    step's warm start, stats). No host sync: the elite is drawn on the device."""
    with autocast(args, obs.device):
        act_dim = model._pi[-1].out_features
        num_pi = int(args.mixture_coef * args.num_samples)
        z = model.h(obs[None])
        pi_actions = torch.empty(horizon, num_pi, act_dim, device=obs.device)
        zp = z.expand(num_pi, -1)
        for t in range(horizon):  # the policy's trajectories, rolled out once
            pi_actions[t] = model.pi(zp, args.min_std)
            zp, _, _ = model.next(zp, pi_actions[t])
        z = z.expand(args.num_samples + num_pi, -1)
        mean = torch.zeros(horizon, act_dim, device=obs.device)
        std = torch.full((horizon, act_dim), 2.0, device=obs.device)
        if prev_mean is not None:
            mean[:-1] = prev_mean[1:]  # warm start from the previous step's plan, shifted by one
        for _ in range(args.iterations):
            noise = torch.randn(horizon, args.num_samples, act_dim, device=obs.device)
            actions = torch.cat([(mean[:, None] + std[:, None] * noise).clamp(-1, 1), pi_actions], dim=1)
            value = value_fn(model, z, actions, args).nan_to_num_(0)  # tdmpc's NaN guard (00523f3)
            elite_value, elite_idx = torch.topk(value, args.num_elites)
            elite_actions = actions[:, elite_idx]
            score = torch.exp(args.temperature * (elite_value - elite_value.max()))
            score = score / score.sum()
            new_mean = (score[None, :, None] * elite_actions).sum(1) / (score.sum() + 1e-9)
            new_std = ((score[None, :, None] * (elite_actions - new_mean[:, None]) ** 2).sum(1) / (score.sum() + 1e-9)).sqrt()
            std = new_std.clamp(std_floor, 2)
            mean = args.momentum * mean + (1 - args.momentum) * new_mean
        action = elite_actions[0, torch.multinomial(score, 1)[0]]  # one elite, drawn by its score; its first action
        if explore:
            action = action + std[0] * torch.randn(act_dim, device=obs.device)  # stored unclamped, as tdmpc
        return action, mean, {"plan_elite_value": elite_value.mean(), "plan_std": std[0].mean()}


def evaluate(model, env, args, global_step, std_floor, device, plan_fn=plan, video=None, progress=None, run_eta="?"):
    """tdmpc's evaluate: --eval-episodes episodes planning without exploration noise, at the training horizon."""
    step = global_step // args.action_repeat  # tdmpc's schedules count agent steps
    horizon = int(min(args.horizon, linear_schedule(1, args.horizon, args.std_schedule_steps, step)))
    returns, start = [], time.time()
    for ep in range(args.eval_episodes):
        obs, done, ret, mean, frames = env.reset(), False, 0.0, None, []
        while not done:
            action, mean, _ = plan_fn(model, torch.as_tensor(obs, device=device), mean, horizon, std_floor, args, False)
            obs, reward, done = env.step(action.cpu().numpy())
            ret += reward
            if progress is not None and progress.due():
                steps, total = ep * args.episode_length + env.t, args.eval_episodes * args.episode_length
                at = f"env step {env.t}/{args.episode_length}, eval ETA {eta(steps, total, start)}, run ETA {run_eta}"
                print(f"  eval episode {ep + 1}/{args.eval_episodes}, {at}")
            if video is not None and ep == 0:
                frames.append(env.render())
        returns.append(ret)
        if frames:
            write_video(video, frames)
    m, sd = np.mean(returns), np.std(returns)
    print(f"eval global_step={global_step}: return {m:.1f} +- {sd:.1f} over {len(returns)} episodes")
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
    E, AR, H, B = args.episode_length, args.action_repeat, args.horizon, args.batch_size
    if parse_env(args.env)[0] == "lqr":
        problems.append(f"--env {args.env}: lqr's actions are unbounded and its episodes end early; pick another task")
    if E % AR or E // AR <= H:
        problems.append(f"--episode-length {E} must be a multiple of --action-repeat {AR} and longer than --horizon {H} steps")
    episodes = -(-B // max(E // AR - H, 1))  # a full buffer samples without replacement from the steps that can start a window
    if args.buffer_size < E:
        problems.append(f"--buffer-size {args.buffer_size} must hold one episode ({E} env steps)")
    elif not args.eval_only and replay_capacity(args) < episodes:
        problems.append(
            f"--total-timesteps and --buffer-size must both be at least {episodes * E} ({episodes} episodes, for the "
            f"windows of one --batch-size {B}), got {args.total_timesteps} and {args.buffer_size}"
        )
    if args.num_elites > args.num_samples + int(args.mixture_coef * args.num_samples):
        problems.append(f"--num-elites {args.num_elites} exceeds the sequences sampled per iteration")
    if args.resume and (args.run_dir is None or not os.path.isfile(Path(args.run_dir, "checkpoint.pt"))):
        problems.append(f"--resume needs --run-dir holding a checkpoint.pt (none in {args.run_dir})")
    if not (args.resume or args.eval_only) and args.run_dir and os.path.isfile(Path(args.run_dir, "checkpoint.pt")):
        problems.append(f"--run-dir {args.run_dir} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir")
    if args.eval_only and args.checkpoint is None:
        problems.append("--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt")
    if args.track and importlib.util.find_spec("wandb") is None:
        problems.append("--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')")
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


def restore(ckpt: dict, flag: str, path, nets: dict, buffer=None, envs=()) -> list:
    """Load a checkpoint.pt into the run (--eval-only: a model.pt's model alone); returns its COUNTERS."""
    try:
        for k, net in nets.items():  # the model first (--eval-only: alone)
            net.load_state_dict(ckpt[k])
    except RuntimeError:  # another layout: the fused heads of the versions before the reference's own networks
        fail(f"{flag} {path}: {OLDER}")
    if buffer is None:
        return []
    if ckpt["buffer"] is not None:
        buffer.load_state_dict(ckpt["buffer"])
    set_rng_state(ckpt["rng"], envs)
    print(f"resumed from {path} at global_step={ckpt['global_step']}")
    return [ckpt[k] for k in COUNTERS]


def rng_state(envs) -> dict:
    """Every RNG the run draws from: python, numpy, torch (cuda), the envs' (numpy's keys as tensors: weights_only)"""
    rngs = [np.random, *(e.random for e in envs)]
    saved = [[kind, torch.from_numpy(key.copy()), *rest] for kind, key, *rest in (r.get_state() for r in rngs)]
    state = {"python": random.getstate(), "numpy": saved[0], "torch": torch.get_rng_state(), "envs": saved[1:]}
    return state | ({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {})


def set_rng_state(state: dict, envs) -> None:
    random.setstate(state["python"])
    for rng, (kind, key, *rest) in zip([np.random, *(e.random for e in envs)], [state["numpy"], *state["envs"]]):
        rng.set_state((kind, key.numpy(), *rest))
    torch.set_rng_state(state["torch"])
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
    """The run's time left: at the planned steps' rate in this process, else an update's time x 2 per step (see docs)."""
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
        args = Args(**{**saved["args"], **{k: getattr(args, k) for k in EVAL_FROM_CLI}})
    args = resolve_defaults(args)
    check_args(args)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    domain, task = parse_env(args.env)
    AR, ep_len = args.action_repeat, args.episode_length // args.action_repeat  # ep_len in agent steps
    env = DMCEnv(domain, task, args.seed, AR, args.episode_length)
    eval_env = DMCEnv(domain, task, args.seed + 10_000, AR, args.episode_length)  # a separate env for evaluation
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    resumed = None
    if args.resume:
        resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", ("args", "model", "optim", "rng", "global_step"))
        check_resume(resumed["args"], args)
    if not args.eval_only:
        check_memory(args, env.obs_dim, env.action_dim, device)

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    machine_info = machine(device, args.bf16)

    model = TOLD(env.obs_dim, env.action_dim, args).to(device)
    target = copy.deepcopy(model).requires_grad_(False)
    plan_fn, loss_fn = plan, model_loss
    if args.compile:
        plan_fn, loss_fn = functools.partial(plan, value_fn=torch.compile(estimate_value)), torch.compile(model_loss)
    global_step, n_updates, skipped, eval_curve, returns, std_floor, wall_before = 0, 0, 0, [], [], 0.5, 0.0
    if args.eval_only:
        restore(saved, "--checkpoint", args.checkpoint, {"model": model})
        global_step, std_floor = saved["global_step"], saved["plan_std" if "plan_std" in saved else "std_floor"]
    else:
        optim, pi_optim = make_optimizers(model, args)
        nets = {"model": model, "target": target, "optim": optim, "pi_optim": pi_optim}
        buffer = ReplayBuffer(
            replay_capacity(args), ep_len, env.obs_dim, env.action_dim, args.horizon, args.per_alpha, args.per_beta, device
        )
        if resumed:
            ckpt_state = restore(resumed, "--resume", run_dir / "checkpoint.pt", nets, buffer, (env, eval_env))
            global_step, n_updates, skipped, eval_curve, returns, std_floor, wall_before = ckpt_state
    make_run_dir(run_dir)
    stop_on_signals(run_dir, args.eval_only)
    if args.track:
        import wandb

        wandb_kw = {"sync_tensorboard": True, "config": vars(args), "name": run_dir.name, "save_code": True}
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, **wandb_kw)
    writer = SummaryWriter(str(run_dir), purge_step=global_step + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    name = "TD-MPC + PLSM" if args.plsm else "TD-MPC"  # PLSM: the run's name
    print(f"{name} on {args.env}: obs {env.obs_dim}, actions {env.action_dim}, action repeat {AR}, device {device}, {run_dir}")

    start_time, step_base, plan_since, update_s = time.time(), global_step, None, None  # the rates of the run's ETA
    progress = Progress(args.progress_interval)
    while not args.eval_only and global_step < args.total_timesteps:
        # ALGO LOGIC: collect one episode, planning from the end of seeding on
        start = global_step // AR  # tdmpc's schedules count agent steps, from the episode's start
        horizon = int(min(args.horizon, linear_schedule(1, args.horizon, args.std_schedule_steps, start)))
        seeding = global_step < args.learning_starts
        plan_since = plan_since or (None if seeding else (global_step, time.time()))
        obs = torch.as_tensor(env.reset(), device=device)
        ep_obs, ep_act, ep_rew, plan_stats, mean, done = [obs], [], [], [], None, False
        while not done:
            if seeding:
                action = torch.empty(env.action_dim, device=device).uniform_(-1, 1)
            else:
                action, mean, stats = plan_fn(model, obs, mean, horizon, std_floor, args, True)
                plan_stats.append(stats)
            next_obs, reward, done = env.step(action.cpu().numpy())
            obs = torch.as_tensor(next_obs, device=device)
            ep_obs.append(obs)
            ep_act.append(action)
            ep_rew.append(reward)
            if progress.due():  # an episode of planning is a long phase of its own
                now, left = global_step + env.t, run_eta(args, global_step, plan_since, update_s)
                seed_eta = eta(now - step_base, args.learning_starts - step_base, start_time)
                phase = f"seeding ETA {seed_eta}, " if seeding else ""
                print(f"global_step={now}, SPS={int((now - step_base) / (time.time() - start_time))}, {phase}run ETA {left}")
        if len(ep_act) != ep_len:  # an --episode-length past the task's time limit
            fail(
                f"an episode of {args.env} ended after {env.t} env steps, before --episode-length {args.episode_length}; "
                "TD-MPC's replay needs episodes of one fixed length"
            )
        global_step += args.episode_length
        buffer.add(torch.stack(ep_obs), torch.stack(ep_act), torch.tensor(ep_rew, device=device))
        writer.add_scalar("charts/episodic_return", sum(ep_rew), global_step)
        writer.add_scalar("charts/episodic_length", args.episode_length, global_step)

        # ALGO LOGIC: one update per agent step of the episode; at the end of seeding, one per seed step
        if global_step >= args.learning_starts:
            first = global_step - args.episode_length < args.learning_starts
            num_updates = args.learning_starts // AR if first and args.learning_starts else ep_len
            base = args.learning_starts // AR if first else start  # tdmpc: update(buffer, step + i)
            history, phase_start = [], time.time()
            for i in range(num_updates):
                std_floor = linear_schedule(0.5, args.min_std, args.std_schedule_steps, base + i)
                stats = update(model, target, optim, pi_optim, buffer, args, n_updates, loss_fn)
                n_updates += 1
                if stats is None:
                    skipped += 1
                    writer.add_scalar("charts/skipped_updates", skipped, global_step)  # rare: logged when it happens
                    continue
                history = compact(history + [stats]) if len(history) >= 50 else history + [stats]
                if progress.due():  # the end of seeding runs one update per seed step (5000 at the defaults)
                    update_s, todo = (time.time() - phase_start) / (i + 1), num_updates - i - 1
                    left = run_eta(args, global_step, plan_since, update_s, todo * update_s)
                    rate = f"{1 / update_s:.1f} updates/s"
                    done_of = f"{'seeding ' if first else ''}updates {i + 1}/{num_updates} at global_step={global_step}"
                    print(f"{done_of}, {rate}, ETA {hms(todo * update_s)} for these updates, run ETA {left}")
            for k, v in (episode_means(history, n_updates, global_step, run_dir) if history else {}).items():
                writer.add_scalar(f"stats/{k}" if k.endswith("norm") else f"losses/{k}", v, global_step)
            writer.add_scalar("charts/std", std_floor, global_step)
        if plan_stats:
            for k in plan_stats[0]:
                writer.add_scalar(f"stats/{k}", torch.stack([s[k] for s in plan_stats]).mean().item(), global_step)
            writer.add_scalar("charts/horizon", horizon, global_step)
        sps = int((global_step - step_base) / (time.time() - start_time))
        writer.add_scalar("charts/SPS", sps, global_step)
        left = run_eta(args, global_step, plan_since, update_s)
        if progress.due(force=global_step >= args.total_timesteps):
            ret = f"episodic_return={sum(ep_rew):.1f}"
            print(f"global_step={global_step}, {ret}, SPS={sps}, updates={n_updates}, run ETA {left}")

        # evaluate every --eval-freq env steps and at the end; checkpoint every --checkpoint-freq env steps
        if global_step % args.eval_freq < args.episode_length or global_step >= args.total_timesteps:
            video = run_dir / "videos" / f"eval_{global_step}.mp4" if args.capture_video else None
            returns = evaluate(model, eval_env, args, global_step, std_floor, device, plan_fn, video, progress, left)
            eval_curve.append([global_step, float(np.mean(returns))])
            writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
        due = args.checkpoint_freq and global_step % args.checkpoint_freq < args.episode_length
        if due and global_step < args.total_timesteps:
            if bad := first_nonfinite({"model": model}):
                stop_nonfinite(bad, n_updates, global_step, run_dir)
            t0, train_time = time.time(), wall_before + time.time() - start_time
            counters = (global_step, n_updates, skipped, eval_curve, returns, std_floor, train_time)
            save_checkpoint(run_dir / "checkpoint.pt", training_state(args, nets, buffer, (env, eval_env), counters))
            writer.add_scalar("charts/checkpoint_write_s", time.time() - t0, global_step)
    if args.eval_only:
        video = run_dir / "videos" / f"eval_{global_step}.mp4" if args.capture_video else None
        returns = evaluate(model, eval_env, args, global_step, std_floor, device, plan_fn, video, progress)
        eval_curve = [[global_step, float(np.mean(returns))]]
    elif args.save_model:
        state = {"args": asdict(args), "model": model.state_dict(), "plan_std": std_floor, "global_step": global_step}
        save_checkpoint(run_dir / "model.pt", state)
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
        wandb.finish()
