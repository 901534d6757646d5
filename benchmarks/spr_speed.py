"""Speed of spr_plsm.py on this machine, fp32 against --bf16 in the same run: prints figures, asserts nothing.

    python benchmarks/spr_speed.py                      # CPU (and the GPU when one is present), torch's thread default
    python benchmarks/spr_speed.py --threads 1 2        # per torch thread count
    python benchmarks/spr_speed.py --channels-last      # + both precisions with channels_last weights and images
    python benchmarks/spr_speed.py --profile            # only: torch.profiler's top ops of one fp32 and one bf16 update
    python benchmarks/spr_speed.py --checkpoint         # + checkpoint size and write time with a full 100k buffer
    python benchmarks/spr_speed.py --n-step-done --threads 1   # only: how --n-step-done reference / any differ on a
                                                        # 3000-step random Breakout stream, and the loss scales at init

One update = what spr_plsm.py runs per gradient step (a PER batch of 32 with K=5 and n=10, then spr_plsm.update: one
augmentation call over all 256 images, online / double-DQN / target / SPR-target passes, the K-step rollout, backward,
two clipped norms, Adam, the SPR and Q target copies; then the priorities). Every variant (SPR+PLSM and SPR, fp32 and
--bf16) runs on its own copy of the same weights, and the variants take turns (A, B, C, D, A, B, ...) so that a shared
host's drift hits all alike; medians after 2 warm-up rounds. Ratios are taken within this run only: the median time
ratio, and the median of the per-round ratios. The fp32 and bf16 (autocast) matmul and convolution peaks are measured
in the same run, interleaved, and each update's FLOP/s (matmul and convolution FLOPs, forward and backward, counted by
torch.utils.flop_counter on one update) is given as a % of its own precision's peaks.
History, not a ratio: the reference mila-iqia/spr + rlpyt took 278.6 ms per update, 6.4 ms per acting step and about
15.4 h per 100k steps on another 2-core CPU on another day (fact sheet "Measured speed").
"""

import argparse
import copy
import functools
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from timing import interleaved

import spr_plsm as S


def peaks(device, repeats: int) -> dict:
    """FLOP/s of a 2048^2 matmul and of a 3x3 convolution (64 -> 64 channels, 128 x 16 x 16), fp32 and under bf16
    autocast as --bf16 runs them, all four interleaved in this run."""
    n = 2048
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1).to(device).requires_grad_(False)
    x = torch.randn(128, 64, 16, 16, device=device)
    flops = {"matmul": 2 * n**3, "conv": 2 * 128 * 16 * 16 * 64 * 64 * 9}

    def bf16(fn):
        def run():
            with torch.autocast(device.type, dtype=torch.bfloat16):
                return fn()

        return run

    calls = {
        ("matmul", "fp32"): lambda: a @ b,
        ("matmul", "bf16"): bf16(lambda: a @ b),
        ("conv", "fp32"): lambda: conv(x),
        ("conv", "bf16"): bf16(lambda: conv(x)),
    }
    return {k: flops[k[0]] / statistics.median(v) for k, v in interleaved(calls, repeats, device).items()}


def filled_buffer(size: int = 5000) -> S.ReplayBuffer:
    rng = np.random.default_rng(0)
    buf = S.ReplayBuffer(size, 0.5)
    for t in range(size):
        buf.add(
            rng.integers(0, 256, (84, 84), dtype=np.uint8),
            t % 200,
            rng.integers(6),
            float(rng.integers(-1, 2)),
            float(t % 200 == 199),
        )
    return buf


def learner_for(plsm: bool, bf16: bool, channels_last: bool, device: torch.device):
    """(model, learner, optimizer, args) as spr_plsm.py's main builds them, on the weights of seed 0."""
    torch.manual_seed(0)
    args = S.Args(plsm=plsm, bf16=bf16)
    model = S.SPRModel(6, args).to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    q_pairs, spr_pairs = S.target_pairs(model, target_q, spr_target)
    learner = {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)  # as spr_plsm.py
    return model, learner, optimizer, args


def update_call(buf, plsm: bool, bf16: bool, channels_last: bool, device):
    model, learner, optimizer, args = learner_for(plsm, bf16, channels_last, device)
    support = torch.linspace(args.v_min, args.v_max, args.n_atoms, device=device)
    real_augment = S.augment

    def one_update():
        batch = buf.sample(args.batch_size, 0.5, args.n_step, args.jumps, args.gamma)
        if channels_last:  # the images in the layout the weights are in
            S.augment = lambda x: real_augment(x).contiguous(memory_format=torch.channels_last)
        try:
            kl, _ = S.update(model, learner, optimizer, batch, args, support, device)
        finally:
            S.augment = real_augment
        buf.update_priorities(batch["idx"], kl)

    def act(bf16: bool = False):
        obs = torch.rand(1, 4, 84, 84, device=device)
        with torch.no_grad(), S.autocast(replace(args, bf16=bf16), device):  # spr_plsm.py acts in fp32 under --bf16 too
            int(S.q_values(model.qnet(obs), support).argmax())

    return one_update, act


def update_flops(buf, plsm: bool, device) -> int:
    """matmul and convolution FLOPs of one update, forward and backward (the same count in both precisions)"""
    one_update, _ = update_call(buf, plsm, False, False, device)
    with FlopCounterMode(display=False) as counter:
        one_update()
    return counter.get_total_flops()


def profile(buf, device, updates: int = 5, rows: int = 15) -> None:
    """torch.profiler's top ops by self time over `updates` SPR+PLSM updates, fp32 then --bf16"""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    for bf16 in (False, True):
        one_update, _ = update_call(buf, True, bf16, False, device)
        for _ in range(3):
            one_update()
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with torch_profile(activities=activities, record_shapes=True) as prof:
            for _ in range(updates):
                one_update()
        sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        print(f"\n== {device.type} SPR+PLSM {'bf16' if bf16 else 'fp32'}: {updates} updates, top ops by self time")
        print(
            prof.key_averages(group_by_input_shape=True).table(
                sort_by=sort, row_limit=rows, max_name_column_width=28, max_shapes_column_width=60
            )
        )


def bench(device, repeats: int, env_ms: float, channels_last: bool) -> None:
    buf = filled_buffer()
    variants = [
        (plsm, bf16, cl)
        for plsm in (True, False)
        for cl in ((False, True) if channels_last else (False,))
        for bf16 in (False, True)
    ]
    updates, acts = {}, {}
    for v in variants:
        updates[v], act = update_call(buf, *v, device)
        if v[1:] == (False, False):  # the acting step, fp32 as spr_plsm.py runs it, and under bf16 autocast
            acts[v[0], "fp32"], acts[v[0], "bf16"] = act, functools.partial(act, True)
    pk = peaks(device, repeats)
    flops = {plsm: update_flops(buf, plsm, device) for plsm in (True, False)}
    times = interleaved(updates, repeats, device)
    act_ms = {k: 1000 * statistics.median(v) + env_ms for k, v in interleaved(acts, 5 * repeats, device).items()}
    print(
        f"\n{device.type}: peaks (medians of {repeats}, interleaved): matmul 2048^2 fp32 {pk['matmul', 'fp32'] / 1e9:.0f} / "
        f"bf16 {pk['matmul', 'bf16'] / 1e9:.0f} GFLOP/s; conv 3x3 64->64 at 128x16x16 fp32 {pk['conv', 'fp32'] / 1e9:.0f} "
        f"/ bf16 {pk['conv', 'bf16'] / 1e9:.0f} GFLOP/s"
    )
    print(
        f"updates: medians of {repeats} interleaved rounds after 2 warm-up ones; acting: of {5 * repeats}; "
        f"ALE 4-frame step {env_ms:.2f} ms; acting step (forward at batch 1 + ALE step), fp32 as spr_plsm.py acts under "
        f"--bf16 too: SPR+PLSM {act_ms[True, 'fp32']:.1f} ms, SPR {act_ms[False, 'fp32']:.1f} ms; under bf16 autocast "
        f"(not used) {act_ms[True, 'bf16']:.1f} / {act_ms[False, 'bf16']:.1f} ms"
    )
    print(
        "| model | precision | layout | update ms (p10-p90) | GFLOP per update | GFLOP/s (% of matmul / conv peak) | "
        "acting step ms | agent steps/s | h per 100k | update speed-up vs fp32: medians, per-round median |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for v in variants:
        plsm, bf16, cl = v
        ts = times[v]
        med, p10, p90 = statistics.median(ts), np.percentile(ts, 10), np.percentile(ts, 90)
        prec = "bf16" if bf16 else "fp32"
        rate = flops[plsm] / med
        act = act_ms[plsm, "fp32"]
        step_ms = act + 2000 * med  # 2 updates per agent step
        base = times[(plsm, False, cl)]
        ratio = f"{statistics.median(base) / med:.2f}x, {statistics.median([a / b for a, b in zip(base, ts)]):.2f}x"
        print(
            f"| {'SPR+PLSM' if plsm else 'SPR'} | {prec} | {'channels_last' if cl else 'contiguous'} | "
            f"{1000 * med:.1f} ({1000 * p10:.1f}-{1000 * p90:.1f}) | {flops[plsm] / 1e9:.1f} | {rate / 1e9:.0f} "
            f"({100 * rate / pk['matmul', prec]:.0f}% / {100 * rate / pk['conv', prec]:.0f}%) | {act:.1f} | "
            f"{1000 / step_ms:.2f} | {100_000 * step_ms / 1000 / 3600:.1f} | {ratio} |"
        )


def bench_env(iters: int = 300) -> float:
    """median ms of one ALE agent step (4 frames) on Pong"""
    env = S.make_env("Pong")
    env.reset(seed=0)
    env.action_space.seed(0)

    def step():
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()

    return 1000 * statistics.median(interleaved({"step": step}, iters, torch.device("cpu"))["step"])


def bench_checkpoint() -> None:
    """checkpoint.pt at the default config after 100k steps: networks, targets, Adam, and the full replay buffer."""
    args = S.Args()
    model = S.SPRModel(6, args)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    loss = model.qnet(torch.rand(2, 4, 84, 84)).sum() + model.predictor(torch.rand(2, 512)).sum()
    loss = loss + sum(p.sum() for p in model.transition.parameters())
    loss.backward()
    optimizer.step()
    buf = S.ReplayBuffer(100_000, 0.5)
    buf.size = buf.capacity
    for with_buffer in (True, False):
        # the targets are copies, as in the script: the same tensors would be stored once (torch.save shares storage)
        state = {
            "args": vars(args),
            "model": model.state_dict(),
            "target_q": copy.deepcopy(model.qnet).state_dict(),
            "spr_target": copy.deepcopy(model.qnet).state_dict(),
            "optimizer": optimizer.state_dict(),
            "rng": S.rng_state(),
        }
        if with_buffer:
            state["buffer"] = buf.state_dict()
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint.pt"
            t = time.perf_counter()
            S.save_checkpoint(path, state, S.Progress(10.0))
            secs = time.perf_counter() - t
            print(
                f"checkpoint {'with' if with_buffer else 'without'} the 100k buffer: {path.stat().st_size / 2**20:.1f} MiB, "
                f"written in {secs:.2f} s"
            )


def random_stream(game: str, steps: int, seed: int) -> tuple[S.ReplayBuffer, int]:
    """Uniformly random play stored as spr_plsm.py's training loop stores it (life loss, game over and time limit are
    dones; the frame stack restarts after each)."""
    env = S.make_env(game)
    env.action_space.seed(seed)
    frame, info = env.reset(seed=seed)
    stack, lives, life_pos = S.push_frame(np.zeros((4, 84, 84), np.uint8), frame), info["lives"], 0
    buf, games = S.ReplayBuffer(steps, 0.5), 0
    for _ in range(steps):
        action = env.action_space.sample()
        frame, reward, terminated, truncated, info = env.step(action)
        life_lost = info["lives"] < lives and not terminated
        lives, done = info["lives"], terminated or truncated or life_lost
        buf.add(stack[-1], life_pos, action, np.sign(reward), float(done))
        if terminated or truncated:
            frame, info = env.reset()
            lives, games = info["lives"], games + 1
        stack = S.push_frame(stack, None) if done else stack
        stack, life_pos = S.push_frame(stack, frame), 0 if done else life_pos + 1
    env.close()
    return buf, games


def compare_n_step_done(game: str = "Breakout", steps: int = 3000, seed: int = 1) -> None:
    """Where --n-step-done reference (SPR's runs) and any (textbook) give different C51 targets on real data, and by how
    much one PER batch's priorities move, at the default config and a fresh init (same weights, noise, augmentation)."""
    args = S.Args()
    buf, games = random_stream(game, steps, seed)
    idx = np.flatnonzero(buf.valid_mask(args.n_step, args.jumps))
    ref = buf.batch(idx, args.n_step, args.jumps, args.gamma)
    any_ = buf.batch(idx, args.n_step, args.jumps, args.gamma, "any")
    differ = ref["done_n"] != any_["done_n"]  # both 0 means no done in t..t+n-1, hence the same bootstrap obs too
    steps_d = buf.dones[(idx[:, None] + np.arange(args.n_step)) % buf.capacity]
    first = np.where(steps_d.any(1), steps_d.argmax(1), -1)
    near, far = differ & (first <= args.jumps), differ & (first > args.jumps)
    print(
        f"\n== --n-step-done on {steps} random {game} steps (seed {seed}): {int(buf.dones[:steps].sum())} dones "
        f"({games} games over); {differ.sum()} of {len(idx)} indices ({100 * differ.mean():.1f}%) differ: "
        f"{near.sum()} bootstrap from s_(t+j), first done at t+1..t+{args.jumps}; {far.sum()} from the next life's "
        f"s_(t+{args.n_step}), first done at t+{args.jumps + 1}..t+{args.n_step - 1}"
    )
    np.random.seed(seed)
    batch_idx = buf.sample(args.batch_size, 0.4, args.n_step, args.jumps, args.gamma)["idx"]
    torch.manual_seed(seed)
    model = S.SPRModel(int(buf.actions.max()) + 1, args)
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    support = torch.linspace(args.v_min, args.v_max, args.n_atoms)
    out, done_n = {}, {}
    for rule in ("reference", "any"):
        np_batch = buf.batch(batch_idx, args.n_step, args.jumps, args.gamma, rule)
        batch = {k: torch.from_numpy(v) for k, v in np_batch.items() if k != "idx"}
        for k in ("returns", "done_n", "dones"):
            batch[k] = batch[k].float()
        batch["weights"] = torch.ones(args.batch_size)  # all priorities are still 1
        torch.manual_seed(seed + 1)
        model.qnet.head.reset_noise()
        with torch.no_grad():
            out[rule] = S.compute_losses(model, target_q, spr_target, batch, args, support)
        done_n[rule] = np_batch["done_n"]
    kl_ref, kl_any = out["reference"][3], out["any"][3]
    moved = ~torch.isclose(kl_ref, kl_any, rtol=1e-6, atol=0)
    gap = (kl_ref - kl_any).abs()
    print(
        f"one PER batch of {args.batch_size} (fresh init): {int(moved.sum())} priorities differ (done_n differs on "
        f"{int((done_n['reference'] != done_n['any']).sum())} rows), max |delta| {gap.max():.2f}; reference "
        f"{[round(v, 2) for v in kl_ref[moved].tolist()]} vs any {[round(v, 2) for v in kl_any[moved].tolist()]}"
    )
    terms = {k: float(v) for k, v in out["reference"][0].items()}
    elements = args.query_channels * 7 * 7
    print(
        f"loss terms at init on this batch: td (C51) {terms['td']:.3f}, spr (5 mean_k(2-2cos)) {terms['spr']:.3f}, "
        f"plsm_reg (beta mean over {elements} elements of h^2) {terms['plsm_reg']:.3f}; a sum over the elements "
        f"instead would be {elements * terms['plsm_reg']:.0f}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, nargs="*", default=[])
    parser.add_argument("--iters", type=int, default=20, help="timed rounds per variant (medians), after 2 warm-ups")
    parser.add_argument("--channels-last", action="store_true", help="also time channels_last weights and images")
    parser.add_argument("--profile", action="store_true", help="only profile fp32 and bf16 SPR+PLSM updates")
    parser.add_argument("--checkpoint", action="store_true")
    parser.add_argument("--n-step-done", action="store_true", help="only compare the two --n-step-done rules")
    parser.add_argument("--seed", type=int, default=1, help="seed of the --n-step-done stream, init and batch")
    opts = parser.parse_args()
    if opts.n_step_done:
        torch.set_num_threads((opts.threads or [torch.get_num_threads()])[0])
        compare_n_step_done(seed=opts.seed)
        sys.exit(0)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    for threads in opts.threads or [torch.get_num_threads()]:
        torch.set_num_threads(threads)
        print(f"\n== torch threads {threads}")
        for device in devices:
            if opts.profile:
                profile(filled_buffer(), device)
            else:
                bench(device, opts.iters, bench_env(), opts.channels_last)
    if opts.checkpoint:
        bench_checkpoint()
