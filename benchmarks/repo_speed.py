"""Speed of repo_plsm.py on this machine, fp32 against --bf16 in the same run; prints figures, asserts nothing.

    python benchmarks/repo_speed.py                       # CPU: peaks, encoder layouts, iteration fp32 / bf16, env step
    python benchmarks/repo_speed.py --device cuda         # the same on a GPU
    python benchmarks/repo_speed.py --reps 20 --threads 2
    python benchmarks/repo_speed.py --env-only            # only the env step and its render, mask and composite

One training iteration = one buffer sample + one world-model update (+ dual step) + one actor-critic update in
imagination, batch 50 x chunk 50, horizon 15, the paper's sizes, with the script's own functions (model_losses and
behaviour_losses under R.autocast, R.optimize, R.dual_step): what repo_plsm.py does 100 times per 1000 env steps.
The fp32 and bf16 iterations run interleaved (fp32, bf16, fp32, ...) after a warm-up, so the ratio of their
medians is a same-run ratio; the fp32 and bf16 matmul (1024^2) and convolution (the encoder's second layer) peaks
are measured in the same run, and each iteration's figure is given as a % of its own precision's roofline (its
matmul FLOPs at the matmul peak plus its convolution FLOPs at the convolution peak, counted by FlopCounterMode).

History, not a denominator (docs/repo_plsm.md, Speed): the reference zchuning/repo, timed on this 2-core CPU on an
earlier day (../shared/reference/spr_repo.md "Measured speed"), took 13.66 s per iteration (with its probe decoder)
and 40.4 ms per env step.
"""

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import datasets  # noqa: E402
import repo_plsm as R  # noqa: E402

CONV_OPS = ("convolution", "_convolution", "convolution_backward")


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, reps: int) -> float:
    """median seconds of fn() over reps, after one warm-up call"""
    fn()
    times = []
    for _ in range(reps):
        sync(device)
        t = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def peaks(device, reps: int = 20) -> dict:
    """GFLOP/s of a 1024^2 matmul and of the encoder's second convolution (forward, batch 490, channels_last on a
    CPU, as the script runs it) in fp32 and bf16."""
    out = {}
    a, b = torch.randn(1024, 1024, device=device), torch.randn(1024, 1024, device=device)
    conv = torch.nn.Conv2d(32, 64, 4, stride=2).to(device)
    x = torch.randn(490, 32, 31, 31, device=device)
    conv_flops = 2 * 490 * 64 * 14 * 14 * 32 * 16
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a2, b2, w, x2 = a.to(dtype), b.to(dtype), conv.to(dtype), x.to(dtype)
        fmt = torch.channels_last if device.type == "cpu" else torch.contiguous_format
        x2 = x2.contiguous(memory_format=fmt)
        with torch.no_grad():
            out[f"matmul_{name}"] = 2 * 1024**3 / timed(lambda a2=a2, b2=b2: a2 @ b2, device, reps) / 1e9
            out[f"conv_{name}"] = conv_flops / timed(lambda w=w, x2=x2: w(x2), device, max(reps // 4, 3)) / 1e9
    return out


def encoder_layouts(device, reps: int, batch: int = 490) -> dict:
    """Seconds of the encoder's forward + backward at batch (10 sequences of 49 frames) in fp32 and bf16, with the
    input contiguous (NCHW) or channels_last, interleaved; the script's Encoder uses the faster layout."""
    torch.manual_seed(0)
    convs = R.Encoder().to(device).convs  # the conv stack alone: Encoder.forward picks its own layout
    x = torch.rand(batch, 3, 64, 64, device=device) * 2 - 1
    variants = {(p, f): None for p in ("fp32", "bf16") for f in ("NCHW", "channels_last")}

    def run(p, f):
        xi = x.contiguous(memory_format=torch.channels_last) if f == "channels_last" else x
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=p == "bf16"):
            y = convs(xi)
        y.square().mean().backward()

    times = {v: [] for v in variants}
    for v in variants:
        run(*v)
    for _ in range(reps):
        for v in variants:
            sync(device)
            t = time.perf_counter()
            run(*v)
            sync(device)
            times[v].append(time.perf_counter() - t)
    return {v: statistics.median(ts) for v, ts in times.items()}


class Iteration:
    """The script's training iteration on a buffer of random pixels; one instance per precision, same seeds."""

    def __init__(self, args: R.Args, device, action_dim: int = 6):
        torch.manual_seed(0)
        np.random.seed(0)
        self.args, self.device = args, device
        self.wm = R.WorldModel(args, action_dim).to(device)
        self.actor = R.Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim).to(device)
        self.value = R.mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1).to(device)
        self.opts = [
            torch.optim.Adam(m.parameters(), lr) for m, lr in ((self.wm, 3e-4), (self.actor, 8e-5), (self.value, 8e-5))
        ]
        self.log_lagrange = torch.tensor(np.log(1e-5), device=device, requires_grad=True)
        self.lagrange_opt = torch.optim.Adam([self.log_lagrange], 1e-4)
        self.buffer = R.SequenceBuffer(2000, (3, 64, 64), action_dim)
        rng = np.random.default_rng(0)
        for _ in range(2000):
            self.buffer.add(rng.integers(0, 255, (3, 64, 64), np.uint8), rng.uniform(-1, 1, action_dim), 0.5, 0.0)

    def __call__(self) -> None:
        args, device, (model_opt, actor_opt, value_opt) = self.args, self.device, self.opts
        o, a, r, d = (torch.from_numpy(x).to(device) for x in self.buffer.sample(args.batch_size, args.chunk_length))
        with R.autocast(args, device):
            terms, stats, (belief, state) = R.model_losses(self.wm, self.log_lagrange, o, a, r, d, args)
        R.optimize(model_opt, sum(terms.values()), self.wm.parameters(), args.grad_clip)
        R.dual_step(self.log_lagrange, self.lagrange_opt, stats["kl_div"] - args.target_kl)
        with R.autocast(args, device):
            losses = R.behaviour_losses(self.wm, self.actor, self.value, belief, state, args)
        actor_params = list(self.actor.parameters())
        R.optimize(actor_opt, losses["actor_loss"], actor_params, args.grad_clip, inputs=actor_params)
        R.optimize(value_opt, losses["value_loss"], self.value.parameters(), args.grad_clip)

    def flops(self) -> tuple[float, float]:
        """(matmul FLOPs, convolution FLOPs) of one iteration, forward and backward"""
        with FlopCounterMode(display=False) as counter:
            self()
        per_op = {str(op).split(".")[1]: n for op, n in counter.get_flop_counts()["Global"].items()}  # aten.mm -> mm
        conv = sum(n for op, n in per_op.items() if op in CONV_OPS)
        return sum(per_op.values()) - conv, conv


def interleaved_iterations(args: R.Args, device, reps: int) -> dict:
    """Medians of reps fp32 and bf16 iterations, interleaved after one warm-up each; wall and process CPU."""
    runs = {p: Iteration(replace(args, bf16=p == "bf16"), device) for p in ("fp32", "bf16")}
    for run in runs.values():
        run()
    wall, cpu = {p: [] for p in runs}, {p: [] for p in runs}
    for i in range(reps):
        for p, run in runs.items():
            sync(device)
            t, c = time.perf_counter(), time.process_time()
            run()
            sync(device)
            wall[p].append(time.perf_counter() - t)
            cpu[p].append(time.process_time() - c)
        print(f"  rep {i + 1}/{reps}: fp32 {wall['fp32'][-1]:.2f} s, bf16 {wall['bf16'][-1]:.2f} s", flush=True)
    ratios = [f / b for f, b in zip(wall["fp32"], wall["bf16"])]
    return {"wall": wall, "cpu": cpu, "ratios": ratios, "flops": runs["fp32"].flops()}


def env_step_times(args: R.Args, device, steps: int) -> dict:
    """ms per env step (policy forward + 2 physics steps + one render + one 4x-supersampled segmentation render +
    compositing), walker-run."""
    train, _ = datasets.background_videos("procedural", None, 64, 4, 100, seed=0, data_dir=tempfile.mkdtemp())
    env = R.DistractingDMC("walker-run", 0, train, 2, 1000)
    wm = R.WorldModel(args, env.action_dim).to(device)
    actor = R.Actor(args.deter_size + args.stoch_size, args.hidden_size, env.action_dim).to(device)
    obs, latent = env.reset(), R.initial_latent(args, env.action_dim, device)
    for _ in range(5):
        obs, *_ = env.step(np.zeros(env.action_dim))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        latent = R.act(wm, actor, latent, obs, args, device, explore=True)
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
    return {
        "env_step_ms": agent_ms / 2,
        "env_step_cpu_ms": agent_cpu_ms / 2,
        "render_ms": rgb_ms,
        "mask_ms": mask_ms,
        "render_composite_ms": composited_ms,
    }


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
    state = {
        "world_model": wm.state_dict(),
        "actor": actor.state_dict(),
        "value": value.state_dict(),
        "optimizers": {k: o.state_dict() for k, o in opts.items()},
        "rng": R.rng_state(()),
    }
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
    p.add_argument("--reps", type=int, default=20, help="interleaved fp32 / bf16 iteration pairs (medians of these)")
    p.add_argument("--layout-reps", type=int, default=20, help="interleaved encoder forward + backward reps per layout")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=50, help="sequences per batch (the script's default: 50)")
    p.add_argument("--chunk-length", type=int, default=50, help="steps per sequence (the script's default: 50)")
    p.add_argument("--no-plsm", action="store_true", help="time RePo's iteration instead of PLSM's")
    p.add_argument("--probe-decoder", action="store_true", help="with the probe decoder (the reference's work)")
    p.add_argument("--skip-checkpoint", action="store_true")
    p.add_argument("--env-only", action="store_true", help="time only the env step (no training iteration, checkpoint)")
    cli = p.parse_args()
    torch.set_num_threads(cli.threads)
    device = torch.device(cli.device)
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    args = R.Args(
        plsm=not cli.no_plsm, probe_decoder=cli.probe_decoder, batch_size=cli.batch_size, chunk_length=cli.chunk_length
    )
    if not cli.env_only:
        pk = peaks(device)
        print(
            "peaks in this run: matmul 1024^2 fp32 {matmul_fp32:.0f}, bf16 {matmul_bf16:.0f} GFLOP/s; encoder conv 2 "
            "(batch 490) fp32 {conv_fp32:.0f}, bf16 {conv_bf16:.0f} GFLOP/s".format(**pk),
            flush=True,
        )
        if cli.layout_reps:
            lay = encoder_layouts(device, cli.layout_reps)
            print(
                f"encoder forward + backward, batch 490, medians of {cli.layout_reps} interleaved: "
                + ", ".join(f"{prec} {fmt} {t * 1e3:.0f} ms" for (prec, fmt), t in lay.items()),
                flush=True,
            )
            for prec in ("fp32", "bf16"):
                print(f"  {prec}: channels_last {lay[prec, 'NCHW'] / lay[prec, 'channels_last']:.2f}x NCHW's speed")
        name = ("RePo (--no-plsm)" if cli.no_plsm else "PLSM") + (" + probe decoder" if cli.probe_decoder else "")
        print(
            f"training iteration, {name}, batch {args.batch_size} x {args.chunk_length}, H {args.horizon}: {cli.reps} "
            "interleaved fp32 / bf16 pairs",
            flush=True,
        )
        it = interleaved_iterations(args, device, cli.reps)
        mm, conv = it["flops"]
        med = {p: statistics.median(it["wall"][p]) for p in ("fp32", "bf16")}
        for prec in ("fp32", "bf16"):
            roofline = mm / (pk[f"matmul_{prec}"] * 1e9) + conv / (pk[f"conv_{prec}"] * 1e9)
            print(
                f"  {prec}: median {med[prec]:.2f} s wall (min {min(it['wall'][prec]):.2f}, max "
                f"{max(it['wall'][prec]):.2f}), {statistics.median(it['cpu'][prec]):.2f} s CPU; "
                f"{mm / 1e9:.0f} GFLOP matmul + {conv / 1e9:.0f} GFLOP conv: {100 * roofline / med[prec]:.0f}% of "
                f"this run's {prec} roofline ({roofline:.2f} s)"
            )
        r = it["ratios"]
        print(
            f"  bf16 speed-up, same run: {med['fp32'] / med['bf16']:.2f}x (ratio of medians); paired ratios median "
            f"{statistics.median(r):.2f}x, min {min(r):.2f}x, max {max(r):.2f}x; bf16 faster in "
            f"{sum(x > 1 for x in r)}/{len(r)} pairs"
        )
    steps = {prec: env_step_times(replace(args, bf16=prec == "bf16"), device, cli.env_steps) for prec in ("fp32", "bf16")}
    for prec, st in steps.items():
        print(
            f"env step, {prec} policy (policy + 2 physics + 1 render + 1 segmentation render + composite) / 2: "
            f"{st['env_step_ms']:.1f} ms wall ({st['env_step_cpu_ms']:.1f} ms CPU in this process; Mesa renders in "
            "its own threads)"
        )
    st = steps["fp32"]
    print(
        f"  render 64x64: {st['render_ms']:.1f} ms; mask (256x256 segmentation, 4x4 blocks): {st['mask_ms']:.1f} "
        f"ms; render + mask + compositing: {st['render_composite_ms']:.1f} ms"
    )
    if not cli.env_only:
        for prec in ("fp32", "bf16"):
            per_env_step = steps[prec]["env_step_ms"] / 1e3 + med[prec] * 100 / 1000  # 100 iterations per 1000 env steps
            print(
                f"projected {name}, {prec}: {per_env_step * 1e4 / 3600:.2f} h per 10k env steps, "
                f"{per_env_step * 1e6 / 3600:.0f} h per 1M env steps, evaluation excluded"
            )
    if not (cli.skip_checkpoint or cli.env_only):
        c = checkpoint_figures()
        print(
            f"checkpoint.pt at the default config: networks + optimisers {c['nets_mb']:.1f} MB in {c['nets_s']:.2f} s; "
            f"+ full 500k-transition buffer {c['buffer_mb'] / 1024:.2f} GB, about {c['buffer_s']:.0f} s "
            "to write here"
        )
