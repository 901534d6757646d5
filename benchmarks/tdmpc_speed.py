"""Speed of tdmpc_plsm.py's plan() and update() at the default acrobot-swingup config; prints figures, asserts nothing.

    python benchmarks/tdmpc_speed.py                    # CPU (or the GPU, when there is one): fp32, --bf16, reference
    python benchmarks/tdmpc_speed.py --compile          # also the torch.compile'd forward passes
    python benchmarks/tdmpc_speed.py --env humanoid-walk
    python benchmarks/tdmpc_speed.py --no-bf16          # fp32 and reference only (a CPU without bfloat16 units)
    python benchmarks/tdmpc_speed.py --end-to-end       # a short run: 500 seeding updates, then 100 planned steps

For --plsm and --no-plsm it prints the median wall time of one plan() (full horizon 5, 512 samples + 25 policy
trajectories, 6 iterations) and one update() (batch 512, horizon 5), the env steps/s they imply after seeding
(action repeat / (plan + update)), and the achieved FLOP/s, counted from the layer shapes, next to the fp32 and the
bf16 matmul peaks measured in the same run (each figure against its own precision's peak). The variants run
interleaved (A, B, C, A, B, C, ...) on the same weights, and every ratio is taken within this run: `bf16` is
`--bf16`; `reference` re-states the reference's step-by-step structure (separate MLPs, one Q at a time, TD targets
per step, unfused Adam), and the script checks that it computes the same loss.
"""

import argparse
import copy
import functools
import os
import statistics
import sys
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from timing import checkpoint_write_figures, interleaved, matmul_peaks, medians, timed  # noqa: E402

import tdmpc_plsm as T  # noqa: E402


def mlp_flops(*dims: int) -> int:
    """Multiply-adds x 2 of one row through Linear layers of these sizes."""
    return 2 * sum(a * b for a, b in zip(dims, dims[1:]))


def count_flops(args: T.Args, obs_dim: int, act_dim: int) -> tuple[float, float]:
    """(plan, update) FLOPs from the layer shapes; backward = 2 x forward where weights get gradients, 1 x where only
    the input does (the frozen Q in the policy loss)."""
    L, M, H, B = args.latent_dim, args.mlp_dim, args.horizon, args.batch_size
    mlp3 = lambda i, o: mlp_flops(i, M, M, o)  # noqa: E731
    enc = mlp_flops(obs_dim, args.enc_dim, L)
    nxt = mlp3(L + act_dim, L) + mlp3(L + act_dim, 1) + (mlp3(L + act_dim, L) if args.plsm else 0)
    q2, pi = 2 * mlp3(L + act_dim, 1), mlp3(L, act_dim)
    num_pi = int(args.mixture_coef * args.num_samples)
    N = args.num_samples + num_pi
    plan = H * num_pi * (pi + nxt) + args.iterations * N * (H * nxt + pi + q2)
    model_fwd = B * enc + H * B * (nxt + q2)  # the graph that gets gradients
    no_grad = 2 * H * B * enc + H * B * (pi + q2)  # target encoder, TD targets
    pi_fwd = (H + 1) * B * (pi + q2)
    update = 3 * model_fwd + no_grad + pi_fwd + (H + 1) * B * (2 * pi + q2)
    return plan, update


class Reference:
    """tdmpc's TOLD and update, step by step, on the weights of a T.TOLD (for timing; plan as T.plan's structure)."""

    def __init__(self, model: T.TOLD):
        self.m = model

    def _mlp(self, x, heads: T.Heads, g: int):
        H = heads.hidden
        y = x @ heads.w1[:, g * H : (g + 1) * H] + heads.b1[g * H : (g + 1) * H]
        y = torch.tanh(F.layer_norm(y, (H,)) * heads.ln_weight[g] + heads.ln_bias[g]) if heads.ln_tanh else F.elu(y)
        return F.elu(y @ heads.w2[g] + heads.b2[g]) @ heads.w3[g] + heads.b3[g]

    def next(self, z, a):
        x = torch.cat([z, a], -1)
        out, reward = self._mlp(x, self.m._next, 0), self._mlp(x, self.m._next, 1)
        if not self.m.plsm:
            return out, reward, None
        return z + self.m._dynamics(torch.cat([out, a], -1)), reward, out

    def Q(self, z, a):
        x = torch.cat([z, a], -1)
        return self._mlp(x, self.m._Q, 0), self._mlp(x, self.m._Q, 1)


def reference_value(model, z, actions, args):
    ref, G, discount = Reference(model), 0, 1
    for t in range(len(actions)):
        z, reward, _ = ref.next(z, actions[t])
        G = G + discount * reward[:, 0]
        discount *= args.discount
    return G + discount * torch.min(*ref.Q(z, model.pi(z, args.min_std)))[:, 0]


def reference_loss(model, target, batch, args):
    """tdmpc's loop: per step, the online Q, the next latent, and under no_grad the target latent and the TD target."""
    obs, next_obs, action, reward, _, weights = batch
    ref, tref = Reference(model), Reference(target)
    z = model.h(obs)
    zs, cons, rew, val, prio, reg = [z.detach()], 0, 0, 0, 0, 0
    for t in range(args.horizon):
        q1, q2 = ref.Q(z, action[t])
        z, r, h = ref.next(z, action[t])
        with torch.no_grad():
            next_z = target.h(next_obs[t])
            zo = model.h(next_obs[t])
            td = reward[t] + args.discount * torch.min(*tref.Q(zo, model.pi(zo, args.min_std)))
        zs.append(z.detach())
        rho = args.rho**t
        cons = cons + rho * (z - next_z).pow(2).mean(1, keepdim=True)
        rew = rew + rho * (r - reward[t]).pow(2)
        val = val + rho * ((q1 - td).pow(2) + (q2 - td).pow(2))
        prio = prio + rho * ((q1 - td).abs() + (q2 - td).abs())
        if h is not None:
            reg = reg + rho * h.pow(2).sum(-1, keepdim=True)
    total = args.consistency_coef * cons.clamp(max=1e4) + args.reward_coef * rew.clamp(max=1e4)
    total = total + args.value_coef * val.clamp(max=1e4) + (args.beta * reg.clamp(max=1e4) if args.plsm else 0)
    stats = {"consistency_loss": cons.detach().mean()}
    return (total[:, 0] * weights).mean(), prio.detach(), stats, torch.stack(zs), {}  # as model_loss: no per-sample terms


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
        runs[bf16] = {"args": args, "env": run_env, "model": model, "target": target, "optims": (optim, pi_optim),
                      "buf": buf, "obs": torch.as_tensor(run_env.reset(), device=device), "mean": None}  # fmt: skip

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
    state = {"args": vars(args), "model": model.state_dict(), "target": target.state_dict(), "optim": optim.state_dict(),
             "pi_optim": pi_optim.state_dict(), "buffer": buf.state_dict(), "rng": T.rng_state((env,))}  # fmt: skip
    checkpoint_write_figures(T.save_checkpoint, state, env_name, episodes)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="acrobot-swingup")
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions per variant (medians), after 2 warm-ups")
    p.add_argument("--end-to-end", action="store_true", help="time a short run (500 seeding updates, 100 planned steps)")
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd forward passes")
    p.add_argument("--no-bf16", action="store_true", help="skip the --bf16 rows (on a CPU without bfloat16 units, where "
                   "bfloat16 is emulated and an order of magnitude slower)")  # fmt: skip
    p.add_argument("--cpu", action="store_true", help="stay on the CPU even when a GPU is there")
    p.add_argument("--checkpoint", action="store_true", help="only time a checkpoint.pt write with a full 1M-step buffer")
    cli = p.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() and not cli.cpu else "cpu")
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"device: {name}; torch {torch.__version__}")
    if cli.checkpoint:
        checkpoint_figures(cli.env)
        sys.exit()
    domain, task = T.parse_env(cli.env)
    env = T.DMCEnv(domain, task, 1, T.resolve_defaults(T.Args(env=cli.env)).action_repeat, 1000)
    if cli.end_to_end:
        end_to_end(cli, env, device)
        sys.exit()
    rows = []
    peaks = matmul_peaks(device, cli.repeats, bf16_too=not cli.no_bf16)
    for plsm in (False, True):
        args = T.resolve_defaults(T.Args(env=cli.env, plsm=plsm))
        torch.manual_seed(0)
        model = T.TOLD(env.obs_dim, env.action_dim, args).to(device)
        target = copy.deepcopy(model).requires_grad_(False)
        ep_len = 1000 // args.action_repeat
        buf = T.ReplayBuffer(40, ep_len, env.obs_dim, env.action_dim, args.horizon, 0.6, 0.4, device)
        for _ in range(40):
            buf.add(torch.randn(ep_len + 1, env.obs_dim, device=device), torch.rand(ep_len, env.action_dim, device=device),
                    torch.rand(ep_len, device=device))  # fmt: skip
        # same weights, same batch: the fused loss equals the reference's step-by-step loss; bf16 stays within rounding
        torch.manual_seed(1)
        batch = buf.sample(args.batch_size)
        losses = {}
        for name, loss_fn, bf16 in (("fp32", T.model_loss, False), ("step-by-step", reference_loss, False),
                                    ("bf16", T.model_loss, True))[: 2 if cli.no_bf16 else 3]:  # fmt: skip
            torch.manual_seed(2)
            with T.autocast(replace(args, bf16=bf16), device):
                losses[name] = loss_fn(model, target, batch, replace(args, bf16=bf16))[0].item()
        print(f"{'plsm' if plsm else 'tdmpc'}: loss on one batch " + ", ".join(f"{k} {v:.6f}" for k, v in losses.items()))
        obs = torch.randn(env.obs_dim, device=device)
        f_plan, f_update = count_flops(args, env.obs_dim, env.action_dim)
        variants = {"fp32": (args, T.estimate_value, T.model_loss, True),
                    "bf16": (replace(args, bf16=True), T.estimate_value, T.model_loss, True),
                    "reference": (args, reference_value, reference_loss, False)}  # fmt: skip
        if cli.no_bf16:
            del variants["bf16"]
        if cli.compile:
            variants["compiled"] = (args, torch.compile(T.estimate_value), torch.compile(T.model_loss), True)
        calls = {}
        for variant, (a, value_fn, loss_fn, fused) in variants.items():
            optim = torch.optim.Adam(model.parameters(), lr=a.learning_rate, fused=fused)  # tdmpc_plsm.py: fused
            pi_optim = torch.optim.Adam(model._pi.parameters(), lr=a.learning_rate, fused=fused)
            calls[f"{variant} plan"] = functools.partial(T.plan, model, obs, None, a.horizon, 0.05, a, True, value_fn)
            calls[f"{variant} update"] = functools.partial(T.update, model, target, optim, pi_optim, buf, a, 0, loss_fn)
        med = medians(interleaved(calls, cli.repeats, device))
        for variant in variants:
            t_plan, t_upd = med[f"{variant} plan"], med[f"{variant} update"]
            rows.append((("plsm" if plsm else "tdmpc"), variant, t_plan, t_upd, f_plan, f_update, args.action_repeat))
    print(f"\nmatmul peaks (2048^2 @ 2048^2, medians of {cli.repeats}, interleaved): fp32 {peaks['fp32'] / 1e9:.0f} GFLOP/s, "
          f"bf16 {peaks['bf16'] / 1e9:.0f} GFLOP/s")  # fmt: skip
    print(f"medians of {cli.repeats} interleaved repetitions after 2 warm-up rounds; % of the variant's precision's peak")
    print("| model | variant | plan ms | plan GFLOP/s (% peak) | update ms | update GFLOP/s (% peak) | env steps/s | "
          "plan, update speed-up vs fp32 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    base = {(m, "fp32"): (tp, tu) for m, v, tp, tu, *_ in rows if v == "fp32"}
    for model_name, variant, tp, tu, fp, fu, ar in rows:
        peak = peaks["bf16" if variant == "bf16" else "fp32"]
        plan_col = f"{1e3 * tp:.1f} | {fp / tp / 1e9:.0f} ({100 * fp / tp / peak:.0f}%)"
        update_col = f"{1e3 * tu:.1f} | {fu / tu / 1e9:.0f} ({100 * fu / tu / peak:.0f}%)"
        bp, bu = base[(model_name, "fp32")]
        print(
            f"| {model_name} | {variant} | {plan_col} | {update_col} | {ar / (tp + tu):.1f} | {bp / tp:.2f}x, {bu / tu:.2f}x |"
        )
