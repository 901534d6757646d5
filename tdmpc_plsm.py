# docs and experiment results can be found at docs/tdmpc_plsm.md
"""TD-MPC (Hansen et al. 2022, v1) with Parsimonious Latent Space Model dynamics: Saanum, Dayan & Schulz (2024), Sec. 3.1.

PLSM:    z = e(s),  h = f(z, a),  z' = z + d(h, a),  r = R(z, a),  loss += beta * ||h||^2   (App. J.4)
TD-MPC:  z = e(s),  z' = d(z, a),  r = R(z, a)                                             (--no-plsm, the original)
Trained from flattened DeepMind Control states; actions come from MPPI planning in the latent space (TOLD model).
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
import time
from dataclasses import asdict, dataclass
from pathlib import Path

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
    """only evaluate the model in --checkpoint (no training). It plans with the checkpoint's settings; of the other
    flags only run control (seed, --eval-episodes, --episode-length, --run-dir, --capture-video, --cuda, --compile) is
    read"""
    checkpoint: str | None = None
    """a model.pt (or a run's checkpoint.pt) to evaluate with --eval-only"""
    checkpoint_freq: int = 5000
    """write the whole training state (replay buffer included) to {run_dir}/checkpoint.pt every N env steps, at the
    end of an episode, atomically (0: never). The default loses at most about 10 minutes of a run on a 2-core CPU
    (5 episodes at about 8 env steps/s), except during the end of seeding's one-off burst of updates (25 minutes at the
    defaults); Ctrl-C and SIGTERM stop the run and fall back to the last checkpoint"""
    checkpoint_buffer: bool = True
    """keep the replay buffer in checkpoint.pt; --no-checkpoint-buffer makes it small, but a resumed run then learns
    only from episodes collected after the resume, so it no longer matches an uninterrupted run"""
    resume: bool = False
    """continue the run in --run-dir from its checkpoint.pt (on CPU the same seed then gives the same numbers)"""
    skip_nonfinite: bool = False
    """skip an update whose loss is not finite (counted in charts/skipped_updates) instead of stopping the run; this
    checks every update, which costs a host sync per update on a GPU"""
    compile: bool = False
    """torch.compile the model's forward passes (plan and update); pays off on a GPU"""
    bf16: bool = False
    """autocast the matmuls to bfloat16 (a CPU's AMX units, a GPU's tensor cores); master weights, Adam's state, losses,
    targets, priorities and the MPPI scores stay fp32. The paper's precision, the default, is fp32"""
    progress_interval: float = 10.0
    """seconds between progress lines on the terminal (training, seeding updates, evaluation); 0 prints them all"""

    # Environment arguments
    env: str = "acrobot-swingup"
    """the DeepMind Control task, DOMAIN-TASK (e.g. finger-turn_hard, cup-catch, quadruped-walk)"""
    action_repeat: int | None = None
    """env steps per agent decision (rewards summed); default tdmpc's task configs: 2 for finger, walker, humanoid and
    dog, 8 for cartpole, 4 otherwise"""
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
    """replay capacity in env steps; default 1M agent steps (1M x action repeat env steps): tdmpc keeps every step of
    the run, up to 1M agent steps"""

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
    """agent steps over which the std floor goes 0.5 -> --min-std and the horizon 1 -> --horizon (tdmpc counts agent
    steps)"""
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
    plsm: bool = True  # PLSM:
    """PLSM dynamics z' = z + d(f(z, a), a) with beta * ||h||^2; --no-plsm is TD-MPC's absolute z' = d(z, a)"""
    beta: float | None = None  # PLSM:
    """weight of the PLSM regulariser beta * ||h||^2; default 0.1, and 0.001 for humanoid (the paper's choices)"""


# The valid range of every numeric flag, "[" / "]" closed and "(" / ")" open ends; every float must also be finite.
# check_args enforces it, and docs/tdmpc_plsm.md lists it (tests/test_flags.py checks both against this table).
BOUNDS = {
    "seed": "[0, 4294957295]",  # numpy seeds are < 2^32, and the eval env's seed adds 10000
    "momentum": "[0, 1)",  # 1 would never move the sampling mean
    "min_std": "(0, 2]",  # the planner clamps its std to [floor, 2]
    "beta": "[0, inf)",  # PLSM:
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
    "cartpole": {"action_repeat": 8},
    "finger": {"action_repeat": 2},
    "walker": {"action_repeat": 2},
    "humanoid": {"action_repeat": 2, "latent_dim": 100, "iterations": 12, "beta": 1e-3},
    "dog": {"action_repeat": 2, "latent_dim": 100, "iterations": 8, "batch_size": 2048, "learning_rate": 3e-4},
}
BASE_DEFAULTS = {"action_repeat": 4, "latent_dim": 50, "iterations": 6, "batch_size": 512, "learning_rate": 1e-3, "beta": 0.1}
# what --eval-only reads from the command line; everything else comes from the checkpoint, so it plans as the run did
EVAL_FROM_CLI = ("exp_name", "seed", "torch_deterministic", "cuda", "track", "wandb_project_name", "wandb_entity",
                 "capture_video", "run_dir", "save_model", "eval_only", "checkpoint", "checkpoint_freq",
                 "checkpoint_buffer", "resume", "skip_nonfinite", "compile", "episode_length", "eval_episodes",
                 "progress_interval")  # fmt: skip
# arguments a resumed run may change; any other difference is refused, since it would change the run
RESUME_MAY_CHANGE = ("total_timesteps", "checkpoint_freq", "checkpoint_buffer", "resume", "run_dir", "track",
                     "wandb_project_name", "wandb_entity", "save_model", "capture_video", "cuda", "compile",
                     "progress_interval")  # fmt: skip


def fail(message: str):
    raise SystemExit(f"tdmpc_plsm.py: error: {message}")


def parse_env(name: str) -> tuple[str, str]:
    """DOMAIN-TASK -> a (domain, task) of dm_control.suite; cup is ball_in_cup, and finger-turn-hard is finger-turn_hard."""
    from dm_control import suite

    domain, _, task = name.partition("-")
    domain = {"cup": "ball_in_cup"}.get(domain, domain)
    task = task.replace("-", "_")
    if (domain, task) not in suite.ALL_TASKS:
        names = {f"{d}-{t}".replace("_", "-"): f"{d}-{t}" for d, t in suite.ALL_TASKS}
        close = [names[n] for n in difflib.get_close_matches(name.lower().replace("_", "-"), names, n=3, cutoff=0.6)]
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        fail(f"--env {name} is not a DeepMind Control task{hint} (every task: dm_control.suite.ALL_TASKS as DOMAIN-TASK)")
    return domain, task


def resolve_defaults(args: Args) -> Args:
    """Fill the per-task defaults, so that saved arguments record concrete values."""
    domain, _ = parse_env(args.env)
    for k, v in {**BASE_DEFAULTS, **TASK_DEFAULTS.get(domain, {})}.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.learning_starts is None:
        args.learning_starts = 5000 * args.action_repeat
    if args.buffer_size is None:
        args.buffer_size = 1_000_000 * args.action_repeat
    return args


def replay_capacity(args: Args) -> int:
    """whole episodes the replay buffer holds"""
    return max(1, min(args.buffer_size, args.total_timesteps) // args.episode_length)


def out_of_bounds(args: Args) -> list[str]:
    """One message for each numeric flag outside its BOUNDS interval, or not finite (NaN fails every comparison)."""
    problems = []
    for name, interval in BOUNDS.items():
        low, high = (float(end) for end in interval[1:-1].split(","))
        value = getattr(args, name)
        if value is None:  # not resolved yet: resolve_defaults fills it
            continue
        above = low < value if interval[0] == "(" else low <= value
        below = value < high if interval[-1] == ")" else value <= high
        inside = above and below
        if not (inside and math.isfinite(value)):
            kind = "a finite number" if isinstance(value, float) else "an integer"
            problems.append(f"--{name.replace('_', '-')} must be {kind} in {interval}, got {value}")
    return problems


def check_args(args: Args) -> None:
    """Stop with one clear line on bad input, before any work is done."""
    problems = out_of_bounds(args)
    if problems:  # the checks below assume every value is in range
        fail("; ".join(problems))
    if parse_env(args.env)[0] == "lqr":
        problems.append(f"--env {args.env}: lqr's actions are unbounded (+-1e10) and its episodes end early, while "
                        "TD-MPC's tanh policy acts in [-1, 1] on fixed-length episodes; pick another task")  # fmt: skip
    if args.episode_length % args.action_repeat or args.episode_length // args.action_repeat <= args.horizon:
        problems.append(f"--episode-length {args.episode_length} must be a multiple of --action-repeat "
                        f"{args.action_repeat} and longer than --horizon {args.horizon} agent steps")  # fmt: skip
    # a full buffer samples without replacement, from the steps that can start a window: enough episodes for a batch
    episodes = -(-args.batch_size // (args.episode_length // args.action_repeat - args.horizon))
    if args.buffer_size < args.episode_length:
        problems.append(f"--buffer-size {args.buffer_size} must hold one episode ({args.episode_length} env steps)")
    elif not args.eval_only and replay_capacity(args) < episodes:
        problems.append(f"--total-timesteps and --buffer-size must both be at least {episodes * args.episode_length} "
                        f"({episodes} episodes, for the windows of one --batch-size {args.batch_size}), got "
                        f"{args.total_timesteps} and {args.buffer_size}")  # fmt: skip
    if args.num_elites > args.num_samples + int(args.mixture_coef * args.num_samples):
        problems.append(f"--num-elites {args.num_elites} exceeds the sequences sampled per iteration")
    if args.resume and (args.run_dir is None or not Path(args.run_dir, "checkpoint.pt").is_file()):
        problems.append(f"--resume needs --run-dir holding a checkpoint.pt (none in {args.run_dir})")
    if args.eval_only and args.checkpoint is None:
        problems.append("--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt")
    if args.track and importlib.util.find_spec("wandb") is None:
        problems.append("--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')")
    if problems:
        fail("; ".join(problems))


class DMCEnv:
    """A dm_control task as tdmpc's env.py builds it: flat float32 states, action repeat summing rewards, and a fixed
    episode length. Actions go to MuJoCo unclamped (it clamps ctrl), as tdmpc stores its noisy plans."""

    def __init__(self, domain: str, task: str, seed: int, action_repeat: int, episode_length: int):
        from dm_control import suite

        self.env = suite.load(domain, task, task_kwargs={"random": seed}, visualize_reward=False)
        self.action_repeat, self.episode_length = action_repeat, episode_length
        self.camera_id = 2 if domain == "quadruped" else 0  # drqv2 / tdmpc's camera choice
        spec = self.env.action_spec()
        if not (np.all(spec.minimum == -1) and np.all(spec.maximum == 1)):
            fail(f"{domain}-{task}'s actions are not in [-1, 1], where TD-MPC's tanh policy acts")
        self.action_dim = spec.shape[0]
        self.obs_dim = sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values())
        self.t = 0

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

    def rng_state(self):
        return self.env.task.random.get_state()  # what reset() draws from: saved so that a resume is exact

    def set_rng_state(self, state) -> None:
        self.env.task.random.set_state(state)


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    return start + (end - start) * min(max(step / duration, 0.0), 1.0)


class ReplayBuffer:
    """tdmpc's helper.ReplayBuffer, kept on the training device: whole fixed-length episodes with prioritized sampling
    of windows of horizon + 1 steps. The last `horizon` steps of every episode get priority 0, so that no window crosses
    an episode end; an episode's final observation is kept apart. Sampling never leaves the device (tdmpc copies every
    priority to the host each update)."""

    def __init__(self, capacity_episodes, ep_len, obs_dim, act_dim, horizon, alpha, beta, device):
        n = capacity_episodes * ep_len
        self.capacity, self.ep_len, self.horizon, self.alpha, self.beta = capacity_episodes, ep_len, horizon, alpha, beta
        self.obs = torch.zeros(n, obs_dim, device=device)
        self.last_obs = torch.zeros(capacity_episodes, obs_dim, device=device)
        self.action = torch.zeros(n, act_dim, device=device)
        self.reward = torch.zeros(n, device=device)
        self.priority = torch.zeros(n, device=device)
        self.episodes = 0  # added so far; the ring overwrites the oldest episode
        self.offsets = torch.arange(horizon + 1, device=device)[:, None]

    def add(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> None:
        """obs (ep_len + 1, obs_dim), action (ep_len, act_dim), reward (ep_len,)"""
        e, L = self.episodes % self.capacity, self.ep_len
        new = self.priority.max() if self.episodes else torch.ones((), device=self.priority.device)  # new = max priority
        self.obs[e * L : (e + 1) * L] = obs[:-1]
        self.last_obs[e] = obs[-1]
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
        probs = p[idxs] / p.sum()
        weights = (n * probs) ** (-self.beta)
        weights = weights / weights.max()  # tdmpc normalises by the batch's largest weight
        win = idxs + self.offsets  # (H+1, B): the window's steps, all inside one episode
        nxt = win + 1
        at_end = (nxt % self.ep_len == 0)[..., None]
        next_obs = torch.where(at_end, self.last_obs[win // self.ep_len], self.obs[nxt % len(self.obs)])
        return self.obs[idxs], next_obs, self.action[win], self.reward[win].unsqueeze(-1), idxs, weights

    def update_priorities(self, idxs: torch.Tensor, priority: torch.Tensor) -> None:
        self.priority[idxs] = priority.clamp(max=1e4) + 1e-6

    def state_dict(self) -> dict:
        n = min(self.episodes, self.capacity)
        return {"episodes": self.episodes, "obs": self.obs[: n * self.ep_len].cpu(), "last_obs": self.last_obs[:n].cpu(),
                "action": self.action[: n * self.ep_len].cpu(), "reward": self.reward[: n * self.ep_len].cpu(),
                "priority": self.priority[: n * self.ep_len].cpu()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.episodes = state["episodes"]
        n = len(state["last_obs"])
        for k in ("obs", "action", "reward", "priority"):
            getattr(self, k)[: n * self.ep_len] = state[k].to(self.obs.device)
        self.last_obs[:n] = state["last_obs"].to(self.obs.device)


# ALGO LOGIC: initialize agent here:
def orthogonal_(weight: torch.Tensor) -> torch.Tensor:
    """tdmpc's orthogonal_init (gain 1) of a weight stored (in, out): orthogonalise it as torch's Linear (out, in)."""
    with torch.no_grad():
        return weight.copy_(nn.init.orthogonal_(torch.empty(weight.shape[::-1])).T)


def mlp(inp: int, hidden: int, out: int, depth: int = 3) -> nn.Sequential:
    """tdmpc's h.mlp: Linear-ELU-Linear-ELU-Linear (depth 2, the state encoder: Linear-ELU-Linear)."""
    dims = [inp] + [hidden] * (depth - 1) + [out]
    layers = []
    for i in range(depth):
        layers += [nn.Linear(dims[i], dims[i + 1]), nn.ELU()]
    for m in layers[::2]:
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)
    return nn.Sequential(*layers[:-1])


class Heads(nn.Module):
    """Several 3-layer MLPs that read the same input x, with the first layers side by side in one matmul (the same
    function as separate MLPs: each has its own weights). `ln_tanh` gives tdmpc's Q form, Linear-LayerNorm-Tanh-Linear-
    ELU-Linear; otherwise h.mlp's Linear-ELU-Linear-ELU-Linear. `zero_last` zeroes a head's last layer, as tdmpc does
    for the reward and the Qs."""

    def __init__(self, inp: int, hidden: int, outs: tuple[int, ...], ln_tanh: bool = False, zero_last=()):
        super().__init__()
        G, self.hidden, self.ln_tanh = len(outs), hidden, ln_tanh
        self.w1 = nn.Parameter(torch.cat([orthogonal_(torch.empty(inp, hidden)) for _ in outs], 1))
        self.b1 = nn.Parameter(torch.zeros(G * hidden))
        if ln_tanh:
            self.ln_weight, self.ln_bias = nn.Parameter(torch.ones(G, hidden)), nn.Parameter(torch.zeros(G, hidden))
        self.w2 = nn.Parameter(torch.stack([orthogonal_(torch.empty(hidden, hidden)) for _ in outs]))
        self.b2 = nn.Parameter(torch.zeros(G, hidden))
        self.w3 = nn.ParameterList([orthogonal_(torch.empty(hidden, o)) * (g not in zero_last) for g, o in enumerate(outs)])
        self.b3 = nn.ParameterList([torch.zeros(o) for o in outs])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        y = torch.addmm(self.b1, x, self.w1)  # (N, G * hidden)
        if self.ln_tanh:
            y = y.view(len(x), -1, self.hidden)
            y = torch.tanh(F.layer_norm(y, (self.hidden,)) * self.ln_weight + self.ln_bias).view(len(x), -1)
        else:
            y = F.elu(y)
        hs = [y[:, g * self.hidden : (g + 1) * self.hidden] for g in range(len(self.b3))]
        layers = zip(hs, self.w2, self.b2, self.w3, self.b3)
        return [torch.addmm(b3, F.elu(torch.addmm(b2, h, w2)), w3) for h, w2, b2, w3, b3 in layers]


class TOLD(nn.Module):
    """tdmpc's TOLD model for states: encoder h, dynamics, reward R, policy pi and twin Q."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        L, M = args.latent_dim, args.mlp_dim
        self.plsm = args.plsm  # PLSM:
        self._encoder = mlp(obs_dim, args.enc_dim, L, depth=2)
        # the dynamics d(z, a) (PLSM: the query f(z, a), |h| = |z|) and the reward R(z, a) read the same x = (z, a)
        self._next = Heads(L + act_dim, M, (L, 1), zero_last=(1,))
        if args.plsm:  # PLSM:
            self._dynamics = mlp(L + act_dim, M, L)  # PLSM: d(h, a), the size of TD-MPC's dynamics network
        self._pi = mlp(L, M, act_dim)
        self._Q = Heads(L + act_dim, M, (1, 1), ln_tanh=True, zero_last=(0, 1))

    # every output comes back in its input's dtype (a no-op without --bf16), so only the matmuls run in bfloat16
    def h(self, obs: torch.Tensor) -> torch.Tensor:
        return self._encoder(obs).to(obs.dtype)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(z', reward, h): the one place that PLSM changes. h is None for TD-MPC."""
        x = torch.cat([z, a], dim=-1)
        out, reward = (y.to(z.dtype) for y in self._next(x))
        if not self.plsm:  # PLSM: TD-MPC's absolute z' = d(z, a)
            return out, reward, None
        h = out  # PLSM: the query h = f(z, a)
        return z + self._dynamics(torch.cat([h, a], dim=-1)).to(z.dtype), reward, h  # PLSM: z' = z + d(h, a)

    def pi(self, z: torch.Tensor, std: float = 0.0) -> torch.Tensor:
        """tanh policy; with std > 0 a truncated-normal sample (noise clipped to +-0.3, action clamped to (-1, 1) with a
        straight-through gradient), as tdmpc's TruncatedNormal.sample(clip=0.3)."""
        mu = torch.tanh(self._pi(z).to(z.dtype))
        if std <= 0:
            return mu
        x = mu + (torch.randn_like(mu) * std).clamp(-0.3, 0.3)
        return x - x.detach() + x.detach().clamp(-1 + 1e-6, 1 - 1e-6)

    def Q(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(N, 2): Q1 and Q2"""
        return torch.cat(self._Q(torch.cat([z, a], dim=-1)), dim=-1).to(z.dtype)


# planning and update
def autocast(args: Args, device: torch.device) -> torch.autocast:
    """--bf16: TOLD's matmuls in bfloat16 under autocast; its outputs come back in fp32 (TOLD's methods cast them)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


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
def plan(model: TOLD, obs: torch.Tensor, prev_mean: torch.Tensor | None, horizon: int, std_floor: float, args: Args,
         explore: bool, value_fn=estimate_value):  # fmt: skip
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


def model_loss(model: TOLD, target: TOLD, batch, args: Args):
    """tdmpc's TDMPC.update loss: (weighted loss, priorities, logged means, detached latents, per-sample terms).

    The per-sample terms are the (B, 1) tensors the weighted loss is made of, and the TD targets (H, B, 1): what the
    reference-fixture tests compare with tdmpc's own locals.

    The TD targets and the target encoder's latents of all H steps are computed in one batch, and the online Q of the
    rolled-out latents after the rollout: the same values as tdmpc's step-by-step loop, as bigger matmuls."""
    obs, next_obs, action, reward, _, weights = batch
    H, B = args.horizon, len(obs)
    z = model.h(obs)
    zs, rewards, hs = [z], [], []
    for t in range(H):
        z, r, h = model.next(z, action[t])
        zs.append(z)
        rewards.append(r)
        hs.append(h)  # PLSM: the queries of the rollout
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
    total = (args.consistency_coef * terms["consistency_loss"].clamp(max=1e4)
             + args.reward_coef * terms["reward_loss"].clamp(max=1e4)
             + args.value_coef * terms["value_loss"].clamp(max=1e4))  # fmt: skip
    if args.plsm:  # PLSM:
        terms["plsm_reg"] = (rho * torch.stack(hs).pow(2).sum(-1, keepdim=True)).sum(0)  # PLSM: ||h||^2 per step
        total = total + args.beta * terms["plsm_reg"].clamp(max=1e4)  # PLSM: same rho, PER weights and 1/H as the rest
    weighted = (total[:, 0] * weights).mean()  # per-sample importance weights (see docs: tdmpc's published runs had none)
    stats = {k: v.detach().mean() * (args.beta if k == "plsm_reg" else 1) for k, v in terms.items()}  # as added
    stats["z_norm"] = zs[0].detach().norm(dim=-1).mean()
    if args.plsm:  # PLSM:
        stats["h_norm"] = hs[0].detach().norm(dim=-1).mean()  # PLSM: how much state the query still carries
    return weighted, priority, stats, torch.stack(zs).detach(), {**terms, "total": total, "td_target": td}


def policy_loss(model: TOLD, zs: torch.Tensor, args: Args) -> torch.Tensor:
    """tdmpc's update_pi: -sum_t rho^t mean min(Q1, Q2)(z_t, pi(z_t)) over the detached latents z_0..z_H."""
    H1, B, _ = zs.shape
    z = zs.flatten(0, 1)
    q = model.Q(z, model.pi(z, args.min_std)).min(-1).values.view(H1, B).mean(1)
    return -(q * args.rho ** torch.arange(H1, device=zs.device, dtype=zs.dtype)).sum()


def make_optimizers(model: TOLD, args: Args) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """tdmpc's two Adams: the model's over every parameter and the policy's; fused (one kernel over all parameters,
    about 4% of an update on a CPU), the same algorithm."""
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
    stats["grad_norm"] = torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip_norm)
    optim.step()
    buffer.update_priorities(batch[4], priority[:, 0])

    pi_params = list(model._pi.parameters())
    with autocast(args, zs.device):
        pi_loss = policy_loss(model, zs, args)
    for p, g in zip(pi_params, torch.autograd.grad(pi_loss, pi_params)):  # gradients reach pi alone: Q stays frozen
        p.grad = g
    torch.nn.utils.clip_grad_norm_(pi_params, args.grad_clip_norm)
    pi_optim.step()
    if n_updates % args.update_freq == 0:
        with torch.no_grad():
            for p, pt in zip(model.parameters(), target.parameters()):
                pt.lerp_(p, args.tau)
    stats["pi_loss"] = pi_loss.detach()
    stats["total_loss"] = weighted.detach()
    return stats


# utilities
def compact(history: list) -> list:
    """The updates' stats as one tensor per term, without a host sync. Thousands of live 0-d tensors (the 5000 seeding
    updates) fragment a CPU heap: RSS grew about 2-3 MB per update until the loop stacked them every 50 updates."""
    return [{k: torch.cat([torch.atleast_1d(s[k]) for s in history]) for k in history[0]}]


def episode_means(history: list, n_updates: int, global_step: int, checkpointing: bool) -> dict:
    """Mean of each logged term over an episode's updates, in one host sync. A non-finite term stops the run with one
    line naming the term and the update; the last checkpoint, written before it, stays on disk."""
    stacked = compact(history)[0]
    bad = [k for k, v in stacked.items() if not torch.isfinite(v).all()]
    if bad:
        term = next((k for k in bad if k.endswith("_loss") or k == "plsm_reg"), bad[0])
        first = n_updates - len(stacked[term]) + int((~torch.isfinite(stacked[term])).nonzero()[0, 0])
        kept = "checkpoint.pt holds the last good state" if checkpointing else "no checkpoint was written"
        fail(f"non-finite {term} at update {first} (by global_step {global_step}); {kept}")
    return {k: v.mean().item() for k, v in stacked.items()}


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
    if made_by not in (None, "tdmpc_plsm.py"):
        fail(f"{flag} {path}: made by {made_by}, not tdmpc_plsm.py")
    saved_args = ckpt.get("args") if isinstance(ckpt, dict) else None
    if not isinstance(saved_args, dict) or any(k not in ckpt for k in keys) or set(saved_args) != set(asdict(Args())):
        fail(f"{flag} {path}: not a checkpoint of this version of tdmpc_plsm.py (made by another script or an older version)")
    return ckpt


def save_checkpoint(path: Path, state: dict) -> None:
    """torch.save to a temporary file, then rename: a kill during the write leaves the previous checkpoint intact, and
    an interrupted write removes its temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        torch.save({"script": "tdmpc_plsm.py", **state}, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def np_to_saved(state: tuple) -> list:
    """A numpy RandomState state in types that torch.load(weights_only=True) accepts."""
    kind, keys, pos, has_gauss, cached = state
    return [kind, torch.from_numpy(keys.copy()), pos, has_gauss, cached]


def saved_to_np(state: list) -> tuple:
    kind, keys, pos, has_gauss, cached = state
    return kind, keys.numpy(), pos, has_gauss, cached


def rng_state(envs) -> dict:
    """Every RNG the run draws from: python, numpy, torch and the environments' task RNGs."""
    state = {"python": random.getstate(), "numpy": np_to_saved(np.random.get_state()), "torch": torch.get_rng_state(),
             "envs": [np_to_saved(e.rng_state()) for e in envs]}  # fmt: skip
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, envs) -> None:
    random.setstate(state["python"])
    np.random.set_state(saved_to_np(state["numpy"]))
    torch.set_rng_state(state["torch"])
    for e, s in zip(envs, state["envs"]):
        e.set_rng_state(saved_to_np(s))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class Progress:
    """Progress lines on the terminal at most every `interval` seconds, each phase with an ETA from its measured rate."""

    def __init__(self, interval: float):
        self.interval, self.last = interval, time.time()

    def due(self, force: bool = False) -> bool:
        now = time.time()
        if force or now - self.last >= self.interval:
            self.last = now
            return True
        return False


def machine(device: torch.device) -> dict:
    """What picks the kernels, and with them the last bits of every float: a seed reproduces a run only where all match."""
    cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo.splitlines() if line.startswith("flags")), [])
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else None
    return {"cpu": cpu or "unknown", "isa": [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags],
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "gpu": gpu}  # fmt: skip


def hms(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    left = int(max(seconds, 0))
    return f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}"


def eta(done: float, total: float, since: float) -> str:
    """the time left for `total` at the rate of `done` since `since` (a time.time()), as h:mm:ss"""
    return hms((total - done) * (time.time() - since) / done if done > 0 else None)


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run_eta(args: Args, global_step: int, plan_since: tuple | None, update_s: float | None, burst_s: float = 0.0) -> str:
    """The whole run's time left: at the rate of planned episodes (their updates included) since they began in this
    process, or before that from the measured time of an update, a plan costing about as much (docs/tdmpc_plsm.md)."""
    if plan_since is not None and global_step > plan_since[0]:
        return eta(global_step - plan_since[0], args.total_timesteps - plan_since[0], plan_since[1])
    planned = args.total_timesteps - max(global_step, args.learning_starts)
    return hms(None if update_s is None else burst_s + planned / args.action_repeat * 2 * update_s)


def check_memory(args: Args, obs_dim: int, act_dim: int, device: torch.device) -> None:
    """Stop before building what will not fit: the parameters with their gradients, Adam's two moments and the target
    copy, and the replay buffer, against the memory of the machine (of the GPU on a GPU)."""
    with torch.device("meta"):  # shapes only: no memory, no random draw
        params = sum(p.numel() for p in TOLD(obs_dim, act_dim, args).parameters())
    episodes = replay_capacity(args)
    need = 4 * (5 * params + episodes * (args.episode_length // args.action_repeat * (obs_dim + act_dim + 2) + obs_dim))
    if device.type == "cuda":
        have = torch.cuda.get_device_properties(device).total_memory
    else:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have:
        fail(
            f"the model and the replay buffer need {need / 2**30:.1f} GiB, more than the {have / 2**30:.1f} GiB of this "
            f"{device.type}; lower --buffer-size (or the model's size)"
        )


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
        print(f"tdmpc_plsm.py: interrupted by {signal.Signals(signum).name}; {how}", file=sys.stderr, flush=True)
        sys.exit(128 + signum)

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def evaluate(model, env, args, agent_step, std_floor, device, plan_fn=plan, video_path: Path | None = None,
             progress: Progress | None = None, run_eta: str = "?"):  # fmt: skip
    """tdmpc's evaluate: --eval-episodes episodes planning without exploration noise, at the training horizon."""
    horizon = int(min(args.horizon, linear_schedule(1, args.horizon, args.std_schedule_steps, agent_step)))
    returns, start = [], time.time()
    for ep in range(args.eval_episodes):
        obs, done, ret, mean, frames = env.reset(), False, 0.0, None, []
        while not done:
            action, mean, _ = plan_fn(model, torch.as_tensor(obs, device=device), mean, horizon, std_floor, args, False)
            obs, reward, done = env.step(action.cpu().numpy())
            ret += reward
            if progress is not None and progress.due():
                done_steps, all_steps = ep * args.episode_length + env.t, args.eval_episodes * args.episode_length
                print(f"  eval episode {ep + 1}/{args.eval_episodes}, env step {env.t}/{args.episode_length}, "
                      f"eval ETA {eta(done_steps, all_steps, start)}, run ETA {run_eta}", flush=True)  # fmt: skip
            if video_path is not None and ep == 0:
                frames.append(env.render())
        returns.append(ret)
        if frames:
            write_video(video_path, frames)
    return returns


def write_video(path: Path, frames: list) -> None:
    import cv2  # opencv-python-headless, a project dependency; imported only when --capture-video is set

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()


def plot_curve(path: Path, curve: list, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([s for s, _ in curve], [r for _, r in curve], marker="o")
    ax.set(xlabel="env steps", ylabel=f"eval return (mean of {title})", title="")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    args = tyro.cli(Args)
    os.environ.setdefault("MUJOCO_GL", "egl" if args.capture_video else "disable")  # before dm_control is imported
    if args.eval_only and args.checkpoint:  # the model's shape comes from the file: a model.pt or a checkpoint.pt
        saved = read_checkpoint(args.checkpoint, "--checkpoint", ("args", "model", "global_step"))
        for k, v in saved["args"].items():
            if k not in EVAL_FROM_CLI:
                setattr(args, k, v)
    args = resolve_defaults(args)
    check_args(args)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    domain, task = parse_env(args.env)
    AR, ep_len = args.action_repeat, args.episode_length // args.action_repeat  # ep_len in agent steps
    env = DMCEnv(domain, task, args.seed, AR, args.episode_length)
    eval_env = DMCEnv(domain, task, args.seed + 10_000, AR, args.episode_length)  # a separate env for evaluation
    if not args.eval_only:
        check_memory(args, env.obs_dim, env.action_dim, device)
    run_dir = Path(args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / ".write_test").touch()
        (run_dir / ".write_test").unlink()
    except OSError as err:
        fail(f"--run-dir {run_dir}: cannot write to it ({err.strerror})")
    stop_on_signals(run_dir)
    resumed = None
    if args.resume:
        resumed = read_checkpoint(run_dir / "checkpoint.pt", "--resume", ("args", "model", "optim", "rng", "global_step"))
        changed = [f"--{k.replace('_', '-')} {v} -> {getattr(args, k)}" for k, v in resumed["args"].items()
                   if k not in RESUME_MAY_CHANGE and getattr(args, k) != v]  # fmt: skip
        if changed:
            fail("--resume with arguments that differ from the checkpoint's: " + "; ".join(changed))
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_dir.name, save_code=True)  # fmt: skip
    writer = SummaryWriter(str(run_dir), purge_step=resumed["global_step"] + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    machine_info = machine(device)
    print("machine: " + ", ".join(f"{k} {' '.join(v) if isinstance(v, list) else v}" for k, v in machine_info.items()))
    if args.bf16 and device.type == "cpu" and not {"avx512_bf16", "amx_bf16"} & set(machine_info["isa"]):
        print("warning: this CPU has no bfloat16 matrix units (avx512_bf16, amx_bf16), so --bf16 is emulated and slower "
              "than fp32 (13x for cwm_plsm's training step on an AVX2 AMD EPYC)")  # fmt: skip

    model = TOLD(env.obs_dim, env.action_dim, args).to(device)
    target = copy.deepcopy(model).requires_grad_(False)
    plan_fn, loss_fn = plan, model_loss
    if args.compile:
        plan_fn, loss_fn = functools.partial(plan, value_fn=torch.compile(estimate_value)), torch.compile(model_loss)
    name = "TD-MPC + PLSM" if args.plsm else "TD-MPC"
    print(f"{name} on {args.env}: obs {env.obs_dim}, actions {env.action_dim}, action repeat {AR}, device {device}, "
          f"run dir {run_dir}")  # fmt: skip

    start_time, wall_before, global_step, step_base = time.time(), 0.0, 0, 0
    progress = Progress(args.progress_interval)
    if args.eval_only:
        model.load_state_dict(saved["model"])
        global_step, std_floor = saved["global_step"], saved["plan_std" if "plan_std" in saved else "std_floor"]
        video = run_dir / "videos" / f"eval_{global_step}.mp4" if args.capture_video else None
        returns = evaluate(model, eval_env, args, global_step // AR, std_floor, device, plan_fn, video, progress)
        eval_curve, skipped = [[global_step, float(np.mean(returns))]], 0
        print(f"eval global_step={global_step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f} "
              f"over {len(returns)} episodes", flush=True)  # fmt: skip
    else:
        optim, pi_optim = make_optimizers(model, args)
        buffer = ReplayBuffer(replay_capacity(args), ep_len, env.obs_dim, env.action_dim, args.horizon, args.per_alpha,
                              args.per_beta, device)  # fmt: skip
        n_updates, skipped, eval_curve, returns, std_floor = 0, 0, [], [], 0.5
        if resumed:
            model.load_state_dict(resumed["model"])
            target.load_state_dict(resumed["target"])
            optim.load_state_dict(resumed["optim"])
            pi_optim.load_state_dict(resumed["pi_optim"])
            if resumed["buffer"] is not None:
                buffer.load_state_dict(resumed["buffer"])
            set_rng_state(resumed["rng"], (env, eval_env))
            global_step, n_updates, skipped = resumed["global_step"], resumed["n_updates"], resumed["skipped"]
            eval_curve, returns, std_floor = resumed["eval_curve"], resumed["eval_returns"], resumed["std_floor"]
            wall_before = resumed["train_time"]
            print(f"resumed from {run_dir / 'checkpoint.pt'} at global_step={global_step}")
        step_base, plan_since, update_s = global_step, None, None  # the rates the run's ETA comes from
        while global_step < args.total_timesteps:
            # ALGO LOGIC: collect one episode, planning from the end of seeding on
            start = global_step // AR  # tdmpc's schedules count agent steps, from the episode's start
            horizon = int(min(args.horizon, linear_schedule(1, args.horizon, args.std_schedule_steps, start)))
            seeding = global_step < args.learning_starts
            plan_since = plan_since or (None if seeding else (global_step, time.time()))
            obs = torch.as_tensor(env.reset(), device=device)
            ep_obs, ep_act, ep_rew, plan_stats = [obs], [], [], []
            mean, done = None, False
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
                if progress.due():  # an episode of planning takes minutes on a CPU
                    now = global_step + env.t
                    seed_eta = eta(now - step_base, args.learning_starts - step_base, start_time)
                    phase = f"seeding ETA {seed_eta}, " if seeding else ""
                    print(f"global_step={now}, SPS={int((now - step_base) / (time.time() - start_time))}, {phase}"
                          f"run ETA {run_eta(args, global_step, plan_since, update_s)}", flush=True)  # fmt: skip
            if len(ep_act) != ep_len:  # an lqr task, or an --episode-length past the task's time limit
                fail(f"an episode of {args.env} ended after {env.t} env steps, before --episode-length "
                     f"{args.episode_length}; TD-MPC's replay needs episodes of one fixed length")  # fmt: skip
            global_step += args.episode_length
            buffer.add(torch.stack(ep_obs), torch.stack(ep_act), torch.tensor(ep_rew, device=device))
            episodic_return = float(sum(ep_rew))
            writer.add_scalar("charts/episodic_return", episodic_return, global_step)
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
                    history.append(stats)
                    if len(history) > 50:
                        history = compact(history)
                    if progress.due():  # the end of seeding runs one update per seed step: 25 minutes on 2 cores
                        update_s = (time.time() - phase_start) / (i + 1)
                        left = run_eta(args, global_step, plan_since, update_s, (num_updates - i - 1) * update_s)
                        print(f"{'seeding ' if first else ''}updates {i + 1}/{num_updates} at global_step={global_step}, "
                              f"{1 / update_s:.1f} updates/s, ETA {hms((num_updates - i - 1) * update_s)} for these "
                              f"updates, run ETA {left}", flush=True)  # fmt: skip
                if history:
                    means = episode_means(history, n_updates, global_step, args.checkpoint_freq > 0)
                    for k, v in means.items():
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
                print(f"global_step={global_step}, episodic_return={episodic_return:.1f}, SPS={sps}, updates={n_updates}, "
                      f"run ETA {left}", flush=True)  # fmt: skip

            # evaluate every --eval-freq env steps and at the end
            if global_step // args.eval_freq > (global_step - args.episode_length) // args.eval_freq or (
                global_step >= args.total_timesteps
            ):
                video = run_dir / "videos" / f"eval_{global_step}.mp4" if args.capture_video else None
                returns = evaluate(model, eval_env, args, global_step // AR, std_floor, device, plan_fn, video, progress, left)
                eval_curve.append([global_step, float(np.mean(returns))])
                writer.add_scalar("eval/episodic_return", eval_curve[-1][1], global_step)
                print(f"eval global_step={global_step}: return {np.mean(returns):.1f} +- {np.std(returns):.1f} "
                      f"over {len(returns)} episodes", flush=True)  # fmt: skip
            if args.checkpoint_freq and (
                global_step // args.checkpoint_freq > (global_step - args.episode_length) // args.checkpoint_freq
            ) and global_step < args.total_timesteps:  # fmt: skip
                if not all(torch.isfinite(p).all() for p in model.parameters()):
                    fail(f"non-finite parameters at global_step {global_step}; checkpoint not written")
                t0 = time.time()
                save_checkpoint(run_dir / "checkpoint.pt", {
                    "args": asdict(args), "model": model.state_dict(), "target": target.state_dict(),
                    "optim": optim.state_dict(), "pi_optim": pi_optim.state_dict(),
                    "buffer": buffer.state_dict() if args.checkpoint_buffer else None, "rng": rng_state((env, eval_env)),
                    "global_step": global_step, "n_updates": n_updates, "skipped": skipped, "eval_curve": eval_curve,
                    "eval_returns": returns, "std_floor": std_floor, "train_time": wall_before + time.time() - start_time,
                })  # fmt: skip
                writer.add_scalar("charts/checkpoint_write_s", time.time() - t0, global_step)
        if args.save_model:
            state = {"args": asdict(args), "model": model.state_dict(), "plan_std": std_floor, "global_step": global_step}
            save_checkpoint(run_dir / "model.pt", state)
            print(f"model saved to {run_dir / 'model.pt'}")

    train_time = time.time() - start_time
    summary = {
        "script": "tdmpc_plsm.py", "env": args.env, "seed": args.seed, "plsm": args.plsm, "beta": args.beta,
        "global_step": global_step, "wall_time_s": wall_before + train_time,
        "sps": 0.0 if args.eval_only else (global_step - step_base) / train_time, "args": asdict(args),
        "machine": machine_info,
        "eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns)),
        "eval_returns": [float(r) for r in returns], "eval_curve": eval_curve, "skipped_updates": skipped,
    }  # fmt: skip
    write_json(run_dir / "summary.json", summary)
    plot_curve(run_dir / "eval_curve.png", eval_curve, f"{args.eval_episodes} episodes, {args.env}")
    print(f"wrote {run_dir / 'summary.json'} and {run_dir / 'eval_curve.png'}")
    writer.close()
    if args.track:
        wandb.finish()
