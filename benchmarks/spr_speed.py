"""Speed of spr_plsm.py on this machine: prints figures, asserts nothing.

    python benchmarks/spr_speed.py                      # CPU (and the GPU when one is present), torch's thread default
    python benchmarks/spr_speed.py --threads 1 2        # per torch thread count
    python benchmarks/spr_speed.py --checkpoint         # + checkpoint size and write time with a full 100k buffer
    python benchmarks/spr_speed.py --n-step-done --threads 1   # only: how --n-step-done reference / any differ on a
                                                        # 3000-step random Breakout stream, and the loss scales at init

One update = what spr_plsm.py runs per gradient step (spr_plsm.update: sample a PER batch of 32 with K=5 and n=10,
one augmentation call over all 224 images, online / double-DQN / target / SPR-target passes, the K-step rollout,
backward, two clipped norms, Adam, priorities, target copies). The reference mila-iqia/spr + rlpyt took 278.6 ms per
update, 6.4 ms per acting step and about 15.4 h per 100k steps on a 2-core CPU (fact sheet "Measured speed"); a
1024x1024 float32 matmul calibration is printed beside the figures, since a shared host's speed drifts.
"""

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import spr_plsm as S  # noqa: E402

REFERENCE_UPDATE_MS, REFERENCE_ACT_MS = 278.6, 6.4


def median_ms(fn, iters: int, warmup: int = 2) -> tuple[float, float, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t))
    return float(np.median(times)), float(np.percentile(times, 10)), float(np.percentile(times, 90))


def matmul_gflops() -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    ms = median_ms(lambda: a @ b, 20)[0]
    return 2 * 1024**3 / (ms / 1000) / 1e9


def filled_buffer(size: int = 5000) -> S.ReplayBuffer:
    rng = np.random.default_rng(0)
    buf = S.ReplayBuffer(size, 0.5)
    for t in range(size):
        buf.add(rng.integers(0, 256, (84, 84), dtype=np.uint8), t % 200, rng.integers(6), float(rng.integers(-1, 2)),
                float(t % 200 == 199))  # fmt: skip
    return buf


def bench_update(plsm: bool, device: torch.device, iters: int) -> dict:
    torch.manual_seed(0)
    np.random.seed(0)
    args = S.Args(plsm=plsm)
    model = S.SPRModel(6, args).to(device)
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    q_pairs, spr_pairs = S.target_pairs(model, target_q, spr_target)
    learner = {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)  # as spr_plsm.py
    support = torch.linspace(args.v_min, args.v_max, args.n_atoms, device=device)
    buf = filled_buffer()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def one_update():
        batch = buf.sample(args.batch_size, 0.5, args.n_step, args.jumps, args.gamma)
        kl, _ = S.update(model, learner, optimizer, batch, args, support, device)
        buf.update_priorities(batch["idx"], kl)
        sync()

    update = median_ms(one_update, iters)
    sample = median_ms(lambda: buf.sample(args.batch_size, 0.5, args.n_step, args.jumps, args.gamma), iters)
    imgs = torch.randint(0, 256, (args.batch_size * (args.jumps + 3), 4, 84, 84), dtype=torch.uint8, device=device)
    aug = median_ms(lambda: (S.augment(imgs), sync()), iters)
    obs = torch.rand(1, 4, 84, 84, device=device)

    def act():
        with torch.no_grad():
            int((torch.softmax(model.qnet(obs), -1) @ support).argmax())

    return {"update": update, "sample": sample, "augment": aug, "act_forward": median_ms(act, 50)}


def bench_env(iters: int = 300) -> float:
    env = S.make_env("Pong")
    env.reset(seed=0)
    env.action_space.seed(0)

    def step():
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()

    return median_ms(step, iters)[0]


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
        state = {"args": vars(args), "model": model.state_dict(), "target_q": copy.deepcopy(model.qnet).state_dict(),
                 "spr_target": copy.deepcopy(model.qnet).state_dict(), "optimizer": optimizer.state_dict(),
                 "rng": S.rng_state()}  # fmt: skip
        if with_buffer:
            state["buffer"] = buf.state_dict()
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint.pt"
            t = time.perf_counter()
            S.save_checkpoint(path, state, S.Progress(10.0))
            secs = time.perf_counter() - t
            print(f"checkpoint {'with' if with_buffer else 'without'} the 100k buffer: {path.stat().st_size / 2**20:.1f} MiB, "
                  f"written in {secs:.2f} s")  # fmt: skip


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
    idx = np.flatnonzero(buf.valid_mask(max(args.n_step, args.jumps)))
    ref = buf.batch(idx, args.n_step, args.jumps, args.gamma)
    any_ = buf.batch(idx, args.n_step, args.jumps, args.gamma, "any")
    differ = ref["done_n"] != any_["done_n"]  # both 0 means no done in t..t+n-1, hence the same bootstrap obs too
    steps_d = buf.dones[(idx[:, None] + np.arange(args.n_step)) % buf.capacity]
    first = np.where(steps_d.any(1), steps_d.argmax(1), -1)
    near, far = differ & (first <= args.jumps), differ & (first > args.jumps)
    print(f"\n== --n-step-done on {steps} random {game} steps (seed {seed}): {int(buf.dones[:steps].sum())} dones "
          f"({games} games over); {differ.sum()} of {len(idx)} indices ({100 * differ.mean():.1f}%) differ: "
          f"{near.sum()} bootstrap from s_(t+j), first done at t+1..t+{args.jumps}; {far.sum()} from the next life's "
          f"s_(t+{args.n_step}), first done at t+{args.jumps + 1}..t+{args.n_step - 1}")  # fmt: skip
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
    print(f"loss terms at init on this batch: td (C51) {terms['td']:.3f}, spr (5 mean_k(2-2cos)) {terms['spr']:.3f}, "
          f"plsm_reg (beta mean over {elements} elements of h^2) {terms['plsm_reg']:.3f}; a sum over the elements "
          f"instead would be {elements * terms['plsm_reg']:.0f}")  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, nargs="*", default=[])
    parser.add_argument("--iters", type=int, default=20)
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
        env_ms = bench_env()
        print(
            f"\n== torch threads {threads}: matmul calibration {matmul_gflops():.1f} GFLOP/s; ALE 4-frame step {env_ms:.2f} ms"
        )
        for device in devices:
            for plsm in (True, False):
                r = bench_update(plsm, device, opts.iters)
                med, p10, p90 = r["update"]
                act = r["act_forward"][0] + env_ms
                hours = 100_000 * (act + 2 * med) / 1000 / 3600
                name = "SPR+PLSM" if plsm else "SPR     "
                print(f"{device.type} {name} update {med:6.1f} ms (p10-p90 {p10:.1f}-{p90:.1f}; "
                      f"reference {REFERENCE_UPDATE_MS} ms: {REFERENCE_UPDATE_MS / med:.2f}x) = {1000 / med:.1f} updates/s"
                      f" | of which PER sample {r['sample'][0]:.1f} ms, augment {r['augment'][0]:.1f} ms"
                      f" | acting step {act:.1f} ms (reference {REFERENCE_ACT_MS}) | {1000 / (act + 2 * med):.2f} agent "
                      f"steps/s -> {hours:.1f} h per 100k steps (reference 15.4 h)")  # fmt: skip
    if opts.checkpoint:
        bench_checkpoint()
