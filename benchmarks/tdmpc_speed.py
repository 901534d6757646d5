"""Speed of tdmpc_plsm.py's plan() and update() against the reference layout as the reference runs it; prints figures,
asserts nothing.

    python benchmarks/tdmpc_speed.py --threads 1 2 --pairs 25     # acrobot-swingup's default config, fp32, CPU
    python benchmarks/tdmpc_speed.py --env humanoid-walk
    python benchmarks/tdmpc_speed.py --bf16 --compile             # also this script's --bf16 / torch.compile'd rows
    python benchmarks/tdmpc_speed.py --end-to-end                 # a short run: 500 seeding updates, 100 planned steps
    python benchmarks/tdmpc_speed.py --checkpoint                 # checkpoint.pt's size and write time, 1M-step buffer

`Reference` below restates nicklashansen/tdmpc (f4d85ec) `src/algorithm/tdmpc.py` and `helper.py` as they run: TOLD's
separate nn.Sequential MLPs (enc, mlp, q, orthogonal_init, the zeroed last layers), `TDMPC.plan` step by step (the
policy rollout, the CEM loop, the elite drawn on the host with np.random.choice), `TDMPC.update` step by step (per step
the online Q, the next latent and, under no_grad, the target latent and the TD target; the 1/H gradient hook;
`update_pi` with track_q_grad) and its optimisers, `torch.optim.Adam(..., lr)` with its defaults. --plsm adds PLSM as the
reference fixture tests/data/tdmpc_v1_plsm_update.pt builds it on the reference (`_query`, z' = z + d(h, a), beta ||h||^2).

Both get the same weights (this script's TOLD has the reference's parameter names) and the same fixed replay batch
(replay sampling is left out: the reference copies every priority to the host). For each --threads count the four
calls take turns, reference plan, this plan, reference update, this update, for --pairs rounds after 2 warm-up rounds;
it prints the medians, the ratio reference / this (above 1: this script is faster) and how many pairs this script won.
"""

import argparse
import copy
import functools
import os
import statistics
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from timing import checkpoint_write_figures, timed

import tdmpc_plsm as T


# ---- the reference, restated: tdmpc's helper.py ----
def ref_enc(obs_dim, enc_dim, latent_dim):
    return nn.Sequential(nn.Linear(obs_dim, enc_dim), nn.ELU(), nn.Linear(enc_dim, latent_dim))


ELU = nn.ELU()  # helper.py's act_fn=nn.ELU() default, one module shared by every MLP


def ref_mlp(in_dim, mlp_dim, out_dim, act_fn=ELU):
    return nn.Sequential(nn.Linear(in_dim, mlp_dim), act_fn, nn.Linear(mlp_dim, mlp_dim), act_fn, nn.Linear(mlp_dim, out_dim))


def ref_q(in_dim, mlp_dim, act_fn=ELU):
    return nn.Sequential(
        nn.Linear(in_dim, mlp_dim),
        nn.LayerNorm(mlp_dim),
        nn.Tanh(),
        nn.Linear(mlp_dim, mlp_dim),
        act_fn,
        nn.Linear(mlp_dim, 1),
    )


def ref_orthogonal_init(m):
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def ref_truncated_normal_sample(mu, std, clip=0.3, low=-1.0, high=1.0, eps=1e-6):
    """helper.TruncatedNormal(mu, std).sample(clip): the noise clipped, the action clamped with a straight-through grad"""
    noise = torch.clamp(torch.randn_like(mu) * std, -clip, clip)
    x = mu + noise
    return x - x.detach() + torch.clamp(x, low + eps, high - eps).detach()


# ---- tdmpc.py ----
class RefTOLD(nn.Module):
    def __init__(self, obs_dim, act_dim, args: T.Args):
        super().__init__()
        L, M, self.plsm = args.latent_dim, args.mlp_dim, args.plsm
        self._encoder = ref_enc(obs_dim, args.enc_dim, L)
        if args.plsm:  # as the reference fixture's PLSM
            self._query = ref_mlp(L + act_dim, M, L)
        self._dynamics = ref_mlp(L + act_dim, M, L)
        self._reward = ref_mlp(L + act_dim, M, 1)
        self._pi = ref_mlp(L, M, act_dim)
        self._Q1, self._Q2 = ref_q(L + act_dim, M), ref_q(L + act_dim, M)
        self.apply(ref_orthogonal_init)
        for m in [self._reward, self._Q1, self._Q2]:
            m[-1].weight.data.fill_(0)
            m[-1].bias.data.fill_(0)

    def track_q_grad(self, enable=True):
        for m in [self._Q1, self._Q2]:
            for p in m.parameters():
                p.requires_grad_(enable)

    def h(self, obs):
        return self._encoder(obs)

    def next(self, z, a):
        x = torch.cat([z, a], dim=-1)
        if not self.plsm:
            return self._dynamics(x), self._reward(x), None
        h = self._query(x)
        return z + self._dynamics(torch.cat([h, a], dim=-1)), self._reward(x), h

    def pi(self, z, std=0):
        mu = torch.tanh(self._pi(z))
        if std > 0:
            return ref_truncated_normal_sample(mu, torch.ones_like(mu) * std)
        return mu

    def Q(self, z, a):
        x = torch.cat([z, a], dim=-1)
        return self._Q1(x), self._Q2(x)


class Reference:
    """tdmpc.py's TDMPC: plan, estimate_value, update, update_pi, _td_target, as the reference runs them"""

    def __init__(self, obs_dim, act_dim, args: T.Args):
        self.cfg, self.act_dim, self.std = args, act_dim, 0.05
        self.model = RefTOLD(obs_dim, act_dim, args)
        self.model_target = copy.deepcopy(self.model)
        self.optim = torch.optim.Adam(self.model.parameters(), lr=args.learning_rate)
        self.pi_optim = torch.optim.Adam(self.model._pi.parameters(), lr=args.learning_rate)
        self.model.eval()
        self.model_target.eval()

    @torch.no_grad()
    def estimate_value(self, z, actions, horizon):
        G, discount = 0, 1
        for t in range(horizon):
            z, reward, _ = self.model.next(z, actions[t])
            G += discount * reward
            discount *= self.cfg.discount
        G += discount * torch.min(*self.model.Q(z, self.model.pi(z, self.cfg.min_std)))
        return G

    @torch.no_grad()
    def plan(self, obs, eval_mode=False, t0=True):
        cfg = self.cfg
        obs = torch.tensor(obs, dtype=torch.float32).unsqueeze(0)
        horizon = cfg.horizon  # at full horizon (step past the schedule)
        num_pi_trajs = int(cfg.mixture_coef * cfg.num_samples)
        if num_pi_trajs > 0:
            pi_actions = torch.empty(horizon, num_pi_trajs, self.act_dim)
            z = self.model.h(obs).repeat(num_pi_trajs, 1)
            for t in range(horizon):
                pi_actions[t] = self.model.pi(z, cfg.min_std)
                z, _, _ = self.model.next(z, pi_actions[t])
        z = self.model.h(obs).repeat(cfg.num_samples + num_pi_trajs, 1)
        mean = torch.zeros(horizon, self.act_dim)
        std = 2 * torch.ones(horizon, self.act_dim)
        if not t0 and hasattr(self, "_prev_mean"):
            mean[:-1] = self._prev_mean[1:]
        for _ in range(cfg.iterations):
            actions = torch.clamp(
                mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(horizon, cfg.num_samples, self.act_dim, device=std.device),
                -1,
                1,
            )
            if num_pi_trajs > 0:
                actions = torch.cat([actions, pi_actions], dim=1)
            value = self.estimate_value(z, actions, horizon).nan_to_num_(0)
            elite_idxs = torch.topk(value.squeeze(1), cfg.num_elites, dim=0).indices
            elite_value, elite_actions = value[elite_idxs], actions[:, elite_idxs]
            max_value = elite_value.max(0)[0]
            score = torch.exp(cfg.temperature * (elite_value - max_value))
            score /= score.sum(0)
            _mean = torch.sum(score.unsqueeze(0) * elite_actions, dim=1) / (score.sum(0) + 1e-9)
            _std = torch.sqrt(
                torch.sum(score.unsqueeze(0) * (elite_actions - _mean.unsqueeze(1)) ** 2, dim=1) / (score.sum(0) + 1e-9)
            )
            _std = _std.clamp_(self.std, 2)
            mean, std = cfg.momentum * mean + (1 - cfg.momentum) * _mean, _std
        score = score.squeeze(1).cpu().numpy()
        actions = elite_actions[:, np.random.choice(np.arange(score.shape[0]), p=score)]
        self._prev_mean = mean
        mean, std = actions[0], _std[0]
        a = mean
        if not eval_mode:
            a += std * torch.randn(self.act_dim, device=std.device)
        return a

    def update_pi(self, zs):
        self.pi_optim.zero_grad(set_to_none=True)
        self.model.track_q_grad(False)
        pi_loss = 0
        for t, z in enumerate(zs):
            a = self.model.pi(z, self.cfg.min_std)
            Q = torch.min(*self.model.Q(z, a))
            pi_loss += -Q.mean() * (self.cfg.rho**t)
        pi_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model._pi.parameters(), self.cfg.grad_clip_norm, error_if_nonfinite=False)
        self.pi_optim.step()
        self.model.track_q_grad(True)
        return pi_loss.item()

    @torch.no_grad()
    def _td_target(self, next_obs, reward):
        next_z = self.model.h(next_obs)
        return reward + self.cfg.discount * torch.min(*self.model_target.Q(next_z, self.model.pi(next_z, self.cfg.min_std)))

    def losses(self, batch):
        """the loss part of TDMPC.update: (weighted loss, priorities, zs, the terms it logs)"""
        cfg = self.cfg
        obs, next_obses, action, reward, idxs, weights = batch
        z = self.model.h(obs)
        zs = [z.detach()]
        consistency_loss, reward_loss, value_loss, priority_loss, plsm_loss = 0, 0, 0, 0, 0
        for t in range(cfg.horizon):
            Q1, Q2 = self.model.Q(z, action[t])
            z, reward_pred, hq = self.model.next(z, action[t])
            with torch.no_grad():
                next_obs = next_obses[t]
                next_z = self.model_target.h(next_obs)
                td_target = self._td_target(next_obs, reward[t])
            zs.append(z.detach())
            rho = cfg.rho**t
            consistency_loss += rho * torch.mean(F.mse_loss(z, next_z, reduction="none"), dim=1, keepdim=True)
            reward_loss += rho * F.mse_loss(reward_pred, reward[t], reduction="none")
            value_loss += rho * (F.mse_loss(Q1, td_target, reduction="none") + F.mse_loss(Q2, td_target, reduction="none"))
            priority_loss += rho * (F.l1_loss(Q1, td_target, reduction="none") + F.l1_loss(Q2, td_target, reduction="none"))
            if hq is not None:
                plsm_loss += rho * hq.pow(2).sum(-1, keepdim=True)
        total_loss = (
            cfg.consistency_coef * consistency_loss.clamp(max=1e4)
            + cfg.reward_coef * reward_loss.clamp(max=1e4)
            + cfg.value_coef * value_loss.clamp(max=1e4)
        )
        if cfg.plsm:
            total_loss = total_loss + cfg.beta * plsm_loss.clamp(max=1e4)
        terms = {"consistency_loss": consistency_loss, "reward_loss": reward_loss, "value_loss": value_loss}
        return (total_loss.squeeze(1) * weights).mean(), priority_loss, zs, {**terms, "total_loss": total_loss}

    def update(self, replay_buffer, step):
        batch = replay_buffer.sample()
        self.optim.zero_grad(set_to_none=True)
        self.model.train()
        weighted_loss, priority_loss, zs, terms = self.losses(batch)
        weighted_loss.register_hook(lambda grad: grad * (1 / self.cfg.horizon))
        weighted_loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip_norm, error_if_nonfinite=False)
        self.optim.step()
        replay_buffer.update_priorities(batch[4], priority_loss.clamp(max=1e4).detach())
        pi_loss = self.update_pi(zs)
        if step % self.cfg.update_freq == 0:
            with torch.no_grad():
                for p, p_target in zip(self.model.parameters(), self.model_target.parameters()):
                    p_target.data.lerp_(p.data, self.cfg.tau)
        self.model.eval()
        logged = {k: float(v.mean().item()) for k, v in terms.items()}  # its return dict: one host sync per term
        return {
            **logged,
            "pi_loss": pi_loss,
            "weighted_loss": float(weighted_loss.mean().item()),
            "grad_norm": float(grad_norm),
        }


class FixedBatch:
    """one replay batch for every update of both (sample() takes the reference's no-argument form too)"""

    def __init__(self, batch):
        self.batch = batch

    def sample(self, batch_size=None):
        return self.batch

    def update_priorities(self, idxs, priorities):
        pass


def compare(cli, env, threads: int) -> None:
    torch.set_num_threads(threads)
    for plsm in (False, True):
        compare_one(cli, env, threads, plsm)


def compare_one(cli, env, threads: int, plsm: bool) -> None:
    args = T.resolve_defaults(T.Args(env=cli.env, plsm=plsm))
    torch.manual_seed(0)
    ours = T.TOLD(env.obs_dim, env.action_dim, args)
    ref = Reference(env.obs_dim, env.action_dim, args)
    ref.model.load_state_dict(ours.state_dict())  # the same weights, under the same names
    ref.model_target.load_state_dict(ours.state_dict())
    target = copy.deepcopy(ours).requires_grad_(False)
    optim, pi_optim = T.make_optimizers(ours, args)
    ep_len = 1000 // args.action_repeat
    buf = T.ReplayBuffer(4, ep_len, env.obs_dim, env.action_dim, args.horizon, 0.6, 0.4, "cpu")
    g = torch.Generator().manual_seed(1)
    for _ in range(4):
        buf.add(
            torch.randn(ep_len + 1, env.obs_dim, generator=g),
            torch.rand(ep_len, env.action_dim, generator=g) * 2 - 1,
            torch.rand(ep_len, generator=g),
        )
    batch = FixedBatch(buf.sample(args.batch_size))
    torch.manual_seed(2)
    ref_loss = ref.losses(batch.batch)[0].item()
    torch.manual_seed(2)
    our_loss = T.model_loss(ours, target, batch.batch, args)[0].item()
    obs = batch.batch[0][0].numpy()
    calls = {
        "reference plan": lambda: ref.plan(obs, t0=True),
        "this plan": lambda: T.plan(ours, torch.as_tensor(obs), None, args.horizon, 0.05, args, True),
        "reference update": lambda: ref.update(batch, 1),
        "this update": lambda: T.update(ours, target, optim, pi_optim, batch, args, 1),
    }
    if cli.bf16:
        bf = replace(args, bf16=True)
        calls["this plan --bf16"] = lambda: T.plan(ours, torch.as_tensor(obs), None, bf.horizon, 0.05, bf, True)
        calls["this update --bf16"] = lambda: T.update(ours, target, optim, pi_optim, batch, bf, 1)
    if cli.compile:
        value_fn, loss_fn = torch.compile(T.estimate_value), torch.compile(T.model_loss)
        calls["this plan --compile"] = lambda: T.plan(
            ours, torch.as_tensor(obs), None, args.horizon, 0.05, args, True, value_fn
        )
        calls["this update --compile"] = lambda: T.update(ours, target, optim, pi_optim, batch, args, 1, loss_fn)
    times = {name: [] for name in calls}
    for i in range(2 + cli.pairs):
        for name, fn in calls.items():
            t = timed(fn, torch.device("cpu"))
            if i >= 2:
                times[name].append(t)
    med = {k: statistics.median(v) for k, v in times.items()}
    model = "tdmpc-plsm" if plsm else "tdmpc"
    print(
        f"\n{model}, {cli.env}, {threads} thread(s), {cli.pairs} pairs; same weights, same batch: loss reference "
        f"{ref_loss:.6f}, this script {our_loss:.6f}"
    )
    print("| call | reference ms | this script ms | reference / this | pairs this script won |")
    print("|---|---|---|---|---|")
    for what in ("plan", "update"):
        r, o = times[f"reference {what}"], times[f"this {what}"]
        won = sum(a > b for a, b in zip(r, o))
        print(
            f"| {what} | {1e3 * med[f'reference {what}']:.1f} | {1e3 * med[f'this {what}']:.1f} | "
            f"{med[f'reference {what}'] / med[f'this {what}']:.2f}x | {won}/{len(r)} |"
        )
    for name in calls:
        if "--" in name:
            ref_name = name.split(" --")[0].replace("this", "reference")
            print(f"| {name} | | {1e3 * med[name]:.1f} | {med[ref_name] / med[name]:.2f}x | |")


def end_to_end(cli, env, device) -> None:
    """A short run as tdmpc_plsm.py's loop runs it, fp32 against --bf16 (acrobot's default model): two seed episodes of
    random actions, 500 updates (the end of seeding), then 100 planned agent steps with one update each. The two take
    turns in 20 + 20 segments (25 updates, then 5 planned steps each), after one warm-up segment each."""
    runs = {}
    for bf16 in (False, True):
        args = T.resolve_defaults(T.Args(env=cli.env, bf16=bf16))
        domain, task = T.parse_env(cli.env)
        run_env = T.DMCEnv(domain, task, 1, args.action_repeat, 1000)
        torch.manual_seed(0)
        model = T.TOLD(run_env.obs_dim, run_env.action_dim, args).to(device)
        target = copy.deepcopy(model).requires_grad_(False)
        optim, pi_optim = T.make_optimizers(model, args)
        ep_len = 1000 // args.action_repeat
        buf = T.ReplayBuffer(4, ep_len, run_env.obs_dim, run_env.action_dim, args.horizon, 0.6, 0.4, device)
        for _ in range(2):
            obs, acts, rews = [torch.as_tensor(run_env.reset(), device=device)], [], []
            for _ in range(ep_len):
                action = torch.empty(run_env.action_dim, device=device).uniform_(-1, 1)
                o, r, _ = run_env.step(action.cpu().numpy())
                obs.append(torch.as_tensor(o, device=device)), acts.append(action), rews.append(r)
            buf.add(torch.stack(obs), torch.stack(acts), torch.tensor(rews, device=device))
        runs[bf16] = {
            "args": args,
            "env": run_env,
            "model": model,
            "target": target,
            "optims": (optim, pi_optim),
            "buf": buf,
            "obs": torch.as_tensor(run_env.reset(), device=device),
            "mean": None,
        }

    def updates(run, k):
        for _ in range(k):
            T.update(run["model"], run["target"], *run["optims"], run["buf"], run["args"], 1)

    def planned_steps(run, k):
        for _ in range(k):
            a = run["args"]
            action, run["mean"], _ = T.plan(run["model"], run["obs"], run["mean"], a.horizon, 0.5, a, True)
            obs, _, done = run["env"].step(action.cpu().numpy())
            run["obs"] = torch.as_tensor(run["env"].reset() if done else obs, device=device)
            updates(run, 1)

    segments = [("warm-up", updates, 2)] + [("seeding updates", updates, 25)] * 20 + [("planned steps", planned_steps, 5)] * 20
    times = {False: [], True: []}
    for name, fn, k in segments:
        for bf16 in (False, True):
            t = timed(functools.partial(fn, runs[bf16], k), device)
            if name != "warm-up":
                times[bf16].append(t)
    fp32, bf16 = sum(times[False]), sum(times[True])
    ratios = [a / b for a, b in zip(times[False], times[True])]
    print(
        f"end to end ({cli.env}, 500 updates + 100 planned steps with updates): fp32 {fp32:.1f} s, bf16 {bf16:.1f} s, "
        f"{fp32 / bf16:.2f}x; median of the 40 interleaved segments' ratios {statistics.median(ratios):.2f}x"
    )


def checkpoint_figures(env_name: str) -> None:
    """Size and write time of checkpoint.pt at the default config, with the buffer of a whole 1M-env-step run."""
    args = T.resolve_defaults(T.Args(env=env_name))
    domain, task = T.parse_env(env_name)
    env = T.DMCEnv(domain, task, 1, args.action_repeat, 1000)
    model = T.TOLD(env.obs_dim, env.action_dim, args)
    target = copy.deepcopy(model)
    optim, pi_optim = torch.optim.Adam(model.parameters()), torch.optim.Adam(model._pi.parameters())
    ep_len, episodes = 1000 // args.action_repeat, args.total_timesteps // 1000
    buf = T.ReplayBuffer(episodes, ep_len, env.obs_dim, env.action_dim, args.horizon, 0.6, 0.4, "cpu")
    for _ in range(episodes):
        buf.add(torch.randn(ep_len + 1, env.obs_dim), torch.rand(ep_len, env.action_dim), torch.rand(ep_len))
    T.update(model, target, optim, pi_optim, buf, args, 0)  # so that Adam has its moments
    state = {
        "args": vars(args),
        "model": model.state_dict(),
        "target": target.state_dict(),
        "optim": optim.state_dict(),
        "pi_optim": pi_optim.state_dict(),
        "buffer": buf.state_dict(),
        "rng": T.rng_state((env,)),
    }
    checkpoint_write_figures(T.save_checkpoint, state, env_name, episodes)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="acrobot-swingup")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time at, in turn")
    p.add_argument("--pairs", type=int, default=25, help="timed rounds (medians), after 2 warm-up rounds")
    p.add_argument("--bf16", action="store_true", help="also time this script's --bf16 (slow where bfloat16 is emulated)")
    p.add_argument("--compile", action="store_true", help="also time this script's torch.compile'd forward passes")
    p.add_argument("--end-to-end", action="store_true", help="time a short run (500 seeding updates, 100 planned steps)")
    p.add_argument("--checkpoint", action="store_true", help="only time a checkpoint.pt write with a full 1M-step buffer")
    cli = p.parse_args()
    print(f"CPU {T.machine(torch.device('cpu'), False)['cpu']}; torch {torch.__version__}")
    if cli.checkpoint:
        checkpoint_figures(cli.env)
        sys.exit()
    domain, task = T.parse_env(cli.env)
    env = T.DMCEnv(domain, task, 1, T.resolve_defaults(T.Args(env=cli.env)).action_repeat, 1000)
    if cli.end_to_end:
        end_to_end(cli, env, torch.device("cpu"))
        sys.exit()
    for n in cli.threads:
        compare(cli, env, n)
