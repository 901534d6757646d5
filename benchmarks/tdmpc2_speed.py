"""Speed of tdmpc2_plsm.py's plan() and update(); prints figures, asserts nothing.

    python benchmarks/tdmpc2_speed.py                         # walker-walk, model sizes 5 and 1, fp32 and --bf16
    python benchmarks/tdmpc2_speed.py --model-sizes 5 --repeats 5 --env acrobot-swingup
    python benchmarks/tdmpc2_speed.py --checkpoint            # checkpoint.pt size and write time, default config
    python benchmarks/tdmpc2_speed.py --compile               # also --compile, fp32 and --bf16
    python benchmarks/tdmpc2_speed.py --no-bf16 --compile     # fp32 eager against --compile (no bf16 units)

For --plsm and --no-plsm at each model size it prints the median wall time of one plan() (horizon 3, 512 samples
of which 24 policy trajectories, 6 iterations) and one update() (batch 256, horizon 3), fp32 and --bf16, the
variants taking turns (A, B, A, B, ...) on the same weights so that the host's drift hits all alike, and the achieved
FLOP/s (matmul FLOPs of one plan and one update, counted by torch.utils.flop_counter) as a % of the fp32 or bf16 matmul
peak (2048^2 @ 2048^2) measured in the same run, each against its own precision's peak. From the medians
it projects one run of --total-timesteps env steps as tdmpc2_plsm.py runs it: seed decisions of random actions, one
update per seed decision at the end of seeding, then one plan and one update per decision; evaluation is given
apart (one plan per eval decision, 10 episodes of 500 decisions each).
"""

import argparse
import functools
import os
import sys
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from timing import checkpoint_write_figures, interleaved, matmul_peaks, medians

import tdmpc2_plsm as T


def hms(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h"


def flops(fn) -> int:
    """the matmul FLOPs of one fn() (forward and backward), as torch's FlopCounterMode counts them"""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def checkpoint_figures(env_name: str) -> None:
    """Size and write time of checkpoint.pt at the default config (5M model), with the buffer of a whole default run
    (1M env steps: 1000 episodes of 500 decisions) and without it, as tdmpc2_plsm.py writes it."""
    args = T.resolve_defaults(T.Args(env=env_name))
    domain, task = T.parse_env(env_name)
    env = T.DMCEnv(domain, task, 1, args.action_repeat, args.episode_length)
    model, scale = T.WorldModel(env.obs_dim, env.action_dim, args), T.RunningScale(args.tau)
    optim, pi_optim = T.make_optimizers(model, args)
    ep_len, episodes = args.episode_length // args.action_repeat, T.replay_capacity(args)
    buf = T.ReplayBuffer(episodes, ep_len, env.obs_dim, env.action_dim, args.horizon, "cpu")
    for _ in range(episodes):
        buf.add(torch.randn(ep_len + 1, env.obs_dim), torch.rand(ep_len, env.action_dim) * 2 - 1, torch.rand(ep_len))
    T.update(model, optim, pi_optim, scale, buf, args)  # so that both Adams hold their moments
    counters = (args.total_timesteps, 0, 0, [], [], 0.0)  # T.COUNTERS: global_step, n_updates, skipped, ...
    nets = {"model": model, "scale": scale, "optim": optim, "pi_optim": pi_optim}
    state = T.training_state(args, nets, buf, (env, env), counters)  # what checkpoint.pt holds
    checkpoint_write_figures(T.save_checkpoint, state, f"{env_name} (model size {args.model_size})", episodes)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--model-sizes", type=int, nargs="+", default=[5, 1])
    p.add_argument("--repeats", type=int, default=20, help="timed repetitions per variant (medians), after 2 warm-ups")
    p.add_argument("--total-timesteps", type=int, default=100_000, help="env steps of the projected run")
    p.add_argument("--no-plsm-too", action=argparse.BooleanOptionalAction, default=True, help="also time --no-plsm")
    p.add_argument("--cpu", action="store_true", help="stay on the CPU even when a GPU is there")
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch intra-op threads (0: torch's default); on a shared, loaded CPU 1 thread avoids OpenMP contention",
    )
    p.add_argument("--checkpoint", action="store_true", help="only time a checkpoint.pt write at the default config")
    p.add_argument("--compile", action="store_true", help="also time --compile (torch.compile'd value estimate and loss)")
    p.add_argument(
        "--no-bf16", action="store_true", help="skip the --bf16 rows (emulated, so slow, on a CPU without bfloat16 units)"
    )
    cli = p.parse_args()
    if cli.threads:
        torch.set_num_threads(cli.threads)
    if cli.checkpoint:
        checkpoint_figures(cli.env)
        sys.exit(0)
    device = torch.device("cuda" if torch.cuda.is_available() and not cli.cpu else "cpu")
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    print(f"device: {name}; torch {torch.__version__}{load}")
    domain, task = T.parse_env(cli.env)
    env = T.DMCEnv(domain, task, 1, 2, 1000)
    peaks = matmul_peaks(device, cli.repeats, bf16_too=not cli.no_bf16)
    rows = []
    for size in cli.model_sizes:
        for plsm in (True, False) if cli.no_plsm_too else (True,):
            args = T.resolve_defaults(T.Args(env=cli.env, model_size=size, plsm=plsm, total_timesteps=cli.total_timesteps))
            args.iterations = 6 + 2 * int(env.action_dim >= 20)
            torch.manual_seed(0)
            model = T.WorldModel(env.obs_dim, env.action_dim, args).to(device)
            buf = T.ReplayBuffer(10, 500, env.obs_dim, env.action_dim, args.horizon, device)
            for _ in range(10):
                buf.add(
                    torch.randn(501, env.obs_dim, device=device),
                    torch.rand(500, env.action_dim, device=device) * 2 - 1,
                    torch.rand(500, device=device),
                )
            obs = torch.randn(env.obs_dim, device=device)
            calls, variants = {}, {"fp32": (args, T.estimate_value, T.model_loss)}
            if not cli.no_bf16:
                variants["bf16"] = (replace(args, bf16=True), T.estimate_value, T.model_loss)
            if cli.compile:
                variants["compiled"] = (args, torch.compile(T.estimate_value), torch.compile(T.model_loss))
            if cli.compile and not cli.no_bf16:  # what a CPU with bf16 units (or a GPU) would run
                variants["bf16 compiled"] = (
                    replace(args, bf16=True),
                    torch.compile(T.estimate_value),
                    torch.compile(T.model_loss),
                )
            for precision, (a, value_fn, loss_fn) in variants.items():
                optim, pi_optim = T.make_optimizers(model, a)
                scale = T.RunningScale(a.tau).to(device)
                calls[f"{precision} plan"] = functools.partial(T.plan, model, obs, None, a, False, value_fn)
                calls[f"{precision} update"] = functools.partial(T.update, model, optim, pi_optim, scale, buf, a, loss_fn)
            med = medians(interleaved(calls, cli.repeats, device))
            # the same matmuls in every variant; counting runs one more (untimed) plan and update on this model
            counted = flops(calls["fp32 plan"]), flops(calls["fp32 update"])
            n_params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("_target"))
            for precision in variants:
                rows.append(
                    (size, n_params, plsm, precision, med[f"{precision} plan"], med[f"{precision} update"], args, counted)
                )
    print(
        f"\nmatmul peaks (2048^2 @ 2048^2, medians of {cli.repeats}, interleaved): fp32 {peaks['fp32'] / 1e9:.0f} GFLOP/s, "
        f"bf16 {peaks['bf16'] / 1e9:.0f} GFLOP/s"
    )
    print(
        f"medians of {cli.repeats} interleaved repetitions after 2 warm-up rounds ({cli.env}, action repeat 2); "
        "GFLOP/s as a % of the variant's precision's peak"
    )
    print(
        f"| model size | parameters | variant | precision | plan ms | plan GFLOP/s (% peak) | update ms | "
        f"update GFLOP/s (% peak) | (plan + update) per env step ms | {cli.total_timesteps // 1000}k env steps, "
        "training | one evaluation (10 episodes) | plan, update speed vs fp32 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    base = {(size, plsm): (tp, tu) for size, _, plsm, precision, tp, tu, *_ in rows if precision == "fp32"}
    for size, n_params, plsm, precision, tp, tu, args, (fp, fu) in rows:
        decisions, seed = args.total_timesteps // 2, args.learning_starts // 2
        train = seed * tu + (decisions - seed) * (tp + tu)  # random seed steps, then one update per seed decision
        evaluation = 10 * 500 * tp
        bp, bu = base[(size, plsm)]
        peak = peaks["bf16" if precision.startswith("bf16") else "fp32"]
        print(
            f"| {size} | {n_params / 1e6:.2f}M | {'plsm' if plsm else 'tdmpc2'} | {precision} | {1e3 * tp:.1f} | "
            f"{fp / tp / 1e9:.0f} ({100 * fp / tp / peak:.0f}%) | {1e3 * tu:.1f} | "
            f"{fu / tu / 1e9:.0f} ({100 * fu / tu / peak:.0f}%) | {1e3 * (tp + tu) / 2:.1f} | {hms(train)} | "
            f"{hms(evaluation)} | {bp / tp:.2f}x, {bu / tu:.2f}x |"
        )
