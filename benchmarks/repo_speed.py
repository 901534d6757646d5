"""Speed of repo_plsm.py on this machine; prints figures, asserts nothing.

    python benchmarks/repo_speed.py                 # CPU: training iteration, env step, projection, checkpoint
    python benchmarks/repo_speed.py --device cuda   # the same on a GPU
    python benchmarks/repo_speed.py --iters 5 --threads 2
    python benchmarks/repo_speed.py --env-only      # only the env step and its render, mask and composite

One training iteration = one buffer sample + one world-model update (+ dual step) + one actor-critic update in
imagination, batch 50 x chunk 50, horizon 15, the paper's sizes: what repo_plsm.py does 100 times per 1000 env steps.
The reference figures (zchuning/repo on a 2-core CPU, ../shared/reference/spr_repo.md "Measured speed"):
13.66 s per iteration (with its probe decoder, 3.0 s of it the decoder's forward), 40.4 ms per env step (it renders
after both action repeats), about 3.9 h per 10k env steps. A matmul calibration is printed beside them, since a
shared host's speed drifts.
"""

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import datasets  # noqa: E402
import repo_plsm as R  # noqa: E402

REFERENCE = {"iteration_s": 13.66, "env_step_ms": 40.4, "hours_per_10k": 3.9}


def matmul_gflops(device, n=1024, reps=20) -> float:
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    a @ b
    sync(device)
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    sync(device)
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def iteration_times(args: R.Args, device, iters: int) -> tuple[list[float], list[float]]:
    """Wall and process-CPU times of full training iterations on a buffer of random pixels. On a shared host the CPU
    time (all threads) is the steadier figure: it counts the work, not the waiting for a core."""
    torch.manual_seed(0)
    np.random.seed(0)
    action_dim = 6
    wm = R.WorldModel(args, action_dim).to(device)
    actor = R.Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim).to(device)
    value = R.mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1).to(device)
    model_opt, actor_opt = torch.optim.Adam(wm.parameters(), 3e-4), torch.optim.Adam(actor.parameters(), 8e-5)
    value_opt = torch.optim.Adam(value.parameters(), 8e-5)
    log_lagrange = torch.tensor(np.log(1e-5), device=device, requires_grad=True)
    lagrange_opt = torch.optim.Adam([log_lagrange], 1e-4)
    buffer = R.SequenceBuffer(2000, (3, 64, 64), action_dim)
    for _ in range(2000):
        buffer.add(np.random.randint(0, 255, (3, 64, 64), np.uint8), np.random.uniform(-1, 1, action_dim), 0.5, 0.0)
    times, cpu = [], []
    for i in range(iters + 1):  # the first is a warm-up
        sync(device)
        t, c = time.perf_counter(), time.process_time()
        o, a, r, d = (torch.from_numpy(x).to(device) for x in buffer.sample(args.batch_size, args.chunk_length))
        terms, stats, (belief, state) = R.model_losses(wm, log_lagrange, o, a, r, d, args)
        model_opt.zero_grad()
        sum(terms.values()).backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), 100)
        model_opt.step()
        R.dual_step(log_lagrange, lagrange_opt, stats["kl_div"] - args.target_kl)
        losses = R.behaviour_losses(wm, actor, value, belief, state, args)
        actor_opt.zero_grad()
        losses["actor_loss"].backward(inputs=list(actor.parameters()))
        torch.nn.utils.clip_grad_norm_(actor.parameters(), 100)
        actor_opt.step()
        value_opt.zero_grad()
        losses["value_loss"].backward()
        value_opt.step()
        sync(device)
        if i:
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return times, cpu


def env_step_times(device, steps: int) -> dict:
    """ms per env step (policy forward + 2 physics steps + one render + one 4x-supersampled segmentation render +
    compositing), walker-run."""
    args = R.Args()
    train, _ = datasets.background_videos("procedural", None, 64, 4, 100, seed=0, data_dir=tempfile.mkdtemp())
    env = R.DistractingDMC("walker-run", 0, train, 2, 1000)
    wm = R.WorldModel(args, env.action_dim).to(device)
    actor = R.Actor(args.deter_size + args.stoch_size, args.hidden_size, env.action_dim).to(device)
    obs, latent = env.reset(), R.initial_latent(args, env.action_dim, device)
    for _ in range(5):
        obs, *_ = env.step(np.zeros(env.action_dim))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        latent = R.act(wm, actor, latent, obs, device, explore=True)
        obs, _, done, _ = env.step(latent[2][0].cpu().numpy())
        if done:
            obs = env.reset()
    agent_ms, agent_cpu_ms = (time.perf_counter() - t) / steps * 1e3, (time.process_time() - c) / steps * 1e3
    t = time.perf_counter()
    for _ in range(steps):
        env.env.physics.render(64, 64, camera_id=0)
    rgb_ms = (time.perf_counter() - t) / steps * 1e3
    t = time.perf_counter()
    for _ in range(steps):
        env.mask()
    mask_ms = (time.perf_counter() - t) / steps * 1e3
    t = time.perf_counter()
    for _ in range(steps):
        env.render()
    composited_ms = (time.perf_counter() - t) / steps * 1e3
    return {"env_step_ms": agent_ms / 2, "env_step_cpu_ms": agent_cpu_ms / 2, "render_ms": rgb_ms, "mask_ms": mask_ms,
            "render_composite_ms": composited_ms}  # fmt: skip


def checkpoint_figures(action_dim: int = 6) -> dict:
    """Size and write time of checkpoint.pt at the default config: the networks and optimisers are written for real;
    the 500k-transition buffer is written at 20k transitions and scaled (its size is exact: uint8 pixels)."""
    args = R.Args()
    wm, actor = R.WorldModel(args, action_dim), R.Actor(230, 200, action_dim)
    value = R.mlp(230, 200, 3, 1)
    opts = {k: torch.optim.Adam(m.parameters()) for k, m in (("model", wm), ("actor", actor), ("value", value))}
    for m in (wm, actor, value):
        for p in m.parameters():
            p.grad = torch.zeros_like(p)
    for o in opts.values():
        o.step()  # materialise Adam's moments
    state = {"world_model": wm.state_dict(), "actor": actor.state_dict(), "value": value.state_dict(),
             "optimizers": {k: o.state_dict() for k, o in opts.items()}, "rng": R.rng_state()}  # fmt: skip
    out = {}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "checkpoint.pt"
        t = time.perf_counter()
        R.save_checkpoint(path, state)
        out["nets_s"], out["nets_mb"] = time.perf_counter() - t, path.stat().st_size / 2**20
        buf = R.SequenceBuffer(20_000, (3, 64, 64), action_dim)
        buf.obs[:] = np.random.randint(0, 255, buf.obs.shape, np.uint8)
        buf.pos, buf.full = 0, True
        t = time.perf_counter()
        R.save_checkpoint(path, {"buffer": buf.state_dict()})
        secs, size = time.perf_counter() - t, path.stat().st_size
    scale = args.buffer_size / 20_000
    out["buffer_mb"], out["buffer_s"] = size * scale / 2**20, secs * scale
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cpu")
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=200)
    p.add_argument("--skip-checkpoint", action="store_true")
    p.add_argument("--env-only", action="store_true", help="time only the env step (no training iteration, checkpoint)")
    cli = p.parse_args()
    torch.set_num_threads(cli.threads)
    device = torch.device(cli.device)
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"matmul calibration: {matmul_gflops(device):.1f} GFLOP/s (1024^2 fp32)")
    results = {}
    iterations = () if cli.env_only else (("PLSM", {}), ("RePo (--no-plsm)", {"plsm": False}),
                                          ("PLSM + probe decoder", {"probe_decoder": True}))  # fmt: skip
    for name, kw in iterations:
        times, cpu = iteration_times(R.Args(**kw), device, cli.iters)
        results[name] = statistics.median(times)
        print(f"training iteration, {name:<22}: median {results[name]:.2f} s wall over {len(times)} "
              f"(min {min(times):.2f}, max {max(times):.2f}), {statistics.median(cpu):.2f} s CPU; reference "
              f"{REFERENCE['iteration_s']} s wall -> {REFERENCE['iteration_s'] / results[name]:.2f}x")  # fmt: skip
    steps = env_step_times(device, cli.env_steps)
    print(f"env step (policy + 2 physics + 1 render + 1 segmentation render + composite) / 2: {steps['env_step_ms']:.1f} ms "
          f"wall ({steps['env_step_cpu_ms']:.1f} ms CPU in this process; Mesa renders in its own threads); "
          f"reference {REFERENCE['env_step_ms']} ms -> {REFERENCE['env_step_ms'] / steps['env_step_ms']:.2f}x")  # fmt: skip
    print(f"  render 64x64: {steps['render_ms']:.1f} ms; mask (256x256 segmentation, 4x4 blocks): {steps['mask_ms']:.1f} "
          f"ms; render + mask + compositing: {steps['render_composite_ms']:.1f} ms")  # fmt: skip
    for name in results.keys() - {"PLSM + probe decoder"}:
        per_env_step = steps["env_step_ms"] / 1e3 + results[name] * 100 / 1000  # 100 iterations per 1000 env steps
        print(f"projected {name}: {per_env_step * 1e4 / 3600:.2f} h per 10k env steps (reference "
              f"{REFERENCE['hours_per_10k']} h), {per_env_step * 1e6 / 3600:.0f} h per 1M env steps, "
              "evaluation excluded")  # fmt: skip
    if not (cli.skip_checkpoint or cli.env_only):
        c = checkpoint_figures()
        print(f"checkpoint.pt at the default config: networks + optimisers {c['nets_mb']:.1f} MB in {c['nets_s']:.2f} s; "
              f"+ full 500k-transition buffer {c['buffer_mb'] / 1024:.2f} GB, about {c['buffer_s']:.0f} s "
              "to write here")  # fmt: skip
