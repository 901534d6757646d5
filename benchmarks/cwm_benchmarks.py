"""Speed and memory of cwm_plsm.py and datasets.py on this machine; prints figures, asserts nothing.

    python benchmarks/cwm_benchmarks.py datagen    # generation time, peak memory and disk size of each default dataset
    python benchmarks/cwm_benchmarks.py train      # training throughput (transitions/s), paper CNN and small extractor
    python benchmarks/cwm_benchmarks.py train --bf16-too   # the same, fp32 against --bf16 end to end, --repeats rounds
    python benchmarks/cwm_benchmarks.py eval       # evaluation time and peak memory at 10,000 eval episodes, flat
                                                   # models and the 9-slot C-SWM (PLSM) model
    python benchmarks/cwm_benchmarks.py checkpoint # checkpoint.pt size and write time at the default config
    python benchmarks/cwm_benchmarks.py cswm       # the slot model's training step against a re-statement of c-swm's
                                                   # modules as c-swm runs them, same weights, interleaved, fp32
    python benchmarks/cwm_benchmarks.py bf16       # one training step (forward, backward, Adam) fp32 against --bf16,
                                                   # interleaved in one process, medians of --repeats, paper CNN,
                                                   # small extractor and the 9-slot C-SWM, batch 512 / 1024
    python benchmarks/cwm_benchmarks.py layout     # one training step with the encoder's input NCHW against
                                                   # channels_last, interleaved, fp32: paper CNN, large and medium
                                                   # extractors (the layouts cwm_plsm.py picks)

Each measurement but bf16, cswm and layout runs in a fresh subprocess (peak RSS is that process's own) with a fresh
data cache. bf16 pays off only where the CPU has bfloat16 matrix units (AMX, `amx_bf16` in /proc/cpuinfo); on AVX2 or
plain AVX-512 it is emulated and slower than fp32, and the machine line the benchmark prints says which this was.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

DATAGEN = """
import resource, sys, time
sys.path.insert(0, {root!r})
import datasets as D
t = time.time()
name = {name!r}
if name in ("shapes", "cubes"):
    getattr(D, name)(1000, 100, seed=1, data_dir={d!r}); getattr(D, name)(10000, 10, seed=2, data_dir={d!r})
elif name in ("pong", "spaceinvaders"):
    D.atari(name, 1000, 10, seed=1, data_dir={d!r}); D.atari(name, 100, 10, seed=2, data_dir={d!r})
elif name == "dsprites":
    D.dsprites(1000, 100, seed=1, data_dir={d!r}); D.dsprites(10000, 10, seed=2, data_dir={d!r})
else:
    D.bouncing(1000, 20, seed=1, data_dir={d!r}); D.bouncing(1000, 10, seed=2, data_dir={d!r})
print(time.time() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
"""

EVAL = """
import resource, sys, time, torch
sys.path.insert(0, {root!r})
import cwm_plsm as C, datasets as D
data = D.shapes(10000, 10, seed=2, data_dir={d!r})
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
torch.manual_seed(0)
args = C.resolve_defaults(C.Args(env="shapes", encoder={encoder!r}, arch={arch!r}))
enc, tr = C.build_model(args, data.obs_shape, data.num_actions, torch.device("cpu"))
t = time.time()
C.evaluate(enc, tr, data, (1, 5, 10), torch.device("cpu"), chunk=args.eval_chunk)
total = time.time() - t
dim = 9 * args.slot_dim if args.arch == "slots" else args.latent_dim
z = torch.randn(10000, dim)
t = time.time()
C.ranking_metrics(z, z + torch.randn(10000, dim), chunk=args.eval_chunk)
print(total, time.time() - t, rss0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
"""


def bf16_rows(repeats: int) -> None:
    """Median seconds of one training step per precision, the two taking turns (A, B, A, B) so drift hits both."""
    import statistics
    import time

    import torch

    sys.path.insert(0, str(ROOT))
    import cwm_plsm as C

    C.machine(torch.device("cpu"), bf16=True)  # prints the machine line (and the emulated-bf16 warning)
    print("| model | batch | fp32 step (ms) | bf16 step (ms) | transitions/s fp32 | bf16 | speedup |")
    print("|---|---|---|---|---|---|---|")
    for name, kw in (
        ("flat, paper CNN", dict(encoder="cnn")),
        ("flat, small extractor", dict(encoder="small")),
        ("cswm-plsm, 9 slots", dict(arch="slots")),
    ):
        steps = {}
        for bf16 in (False, True):
            torch.manual_seed(0)
            args = C.resolve_defaults(C.Args(env="shapes", bf16=bf16, **kw))
            enc, tr = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
            opt = C.make_optimizer(enc, tr, args)
            B = args.batch_size
            obs, nxt = (torch.randint(0, 256, (B, 3, 50, 50), dtype=torch.uint8) for _ in range(2))
            act, neg = torch.randint(0, 36, (B,)), torch.randperm(B)

            def step(enc=enc, tr=tr, opt=opt, args=args, obs=obs, nxt=nxt, act=act, neg=neg):
                terms, _, _ = C.step_losses(enc, tr, obs, nxt, act, neg, args, 1.0)
                opt.zero_grad(set_to_none=True)
                sum(terms.values()).backward()
                opt.step()

            steps[bf16] = step
        times = {False: [], True: []}
        for i in range(repeats + 2):  # 2 warm-up rounds
            for bf16 in (False, True):
                t = time.perf_counter()
                steps[bf16]()
                if i >= 2:
                    times[bf16].append(time.perf_counter() - t)
        fp32, bf = statistics.median(times[False]), statistics.median(times[True])
        print(
            f"| {name} | {B} | {1e3 * fp32:.1f} | {1e3 * bf:.1f} | {B / fp32:.0f} | {B / bf:.0f} | {fp32 / bf:.2f}x |",
            flush=True,
        )


def layout_rows(repeats: int, models: list, batch: int | None) -> None:
    """One training step (forward, backward, Adam) with the encoder's input NCHW against channels_last (what
    cwm_plsm.py uses for the paper CNN and the medium / large extractors), on the same model, taking turns (A, B, A, B);
    the first step's losses of the two layouts are printed side by side (fresh copies of the same weights)."""
    import copy
    import functools

    import torch
    from timing import interleaved, medians

    sys.path.insert(0, str(ROOT))
    import cwm_plsm as C

    C.machine(torch.device("cpu"), bf16=False)  # prints the machine line
    print(
        "| model | encoder | batch | NCHW step (ms) | channels_last step (ms) | speed-up | first-step loss NCHW, "
        "channels_last |"
    )
    print("|---|---|---|---|---|---|---|")
    cases = {"flat": ("flat, shapes", dict(env="shapes"), (3, 50, 50), 20),
             "cubes": ("cswm-plsm, cubes", dict(env="cubes", arch="slots"), (3, 50, 50), 36),
             "pong": ("cswm-plsm, pong", dict(env="pong", arch="slots"), (6, 50, 50), 6)}  # fmt: skip
    for name, kw, shape, n_actions in (cases[m] for m in models):
        torch.manual_seed(0)
        args = C.resolve_defaults(C.Args(**kw))
        enc, tr = C.build_model(args, shape, n_actions, torch.device("cpu"))
        B = batch or args.batch_size
        obs, nxt = (torch.randint(0, 256, (B, *shape), dtype=torch.uint8) for _ in range(2))
        act, neg = torch.randint(0, n_actions, (B,)), torch.randperm(B)

        def make_step(enc, tr, args=args, batch=(obs, nxt, act, neg)):
            opt = C.make_optimizer(enc, tr, args)

            def one_step(channels_last):
                enc.channels_last = channels_last
                terms, _, _ = C.step_losses(enc, tr, *batch, args, 1.0)
                opt.zero_grad(set_to_none=True)
                loss = sum(terms.values())
                loss.backward()
                opt.step()
                return loss.item()

            return one_step

        first = [make_step(copy.deepcopy(enc), copy.deepcopy(tr))(layout) for layout in (False, True)]
        step = make_step(enc, tr)
        calls = {layout: functools.partial(step, layout) for layout in (False, True)}
        med = medians(interleaved(calls, repeats, torch.device("cpu")))  # after 2 warm-up rounds
        nchw, cl = med[False], med[True]
        print(
            f"| {name} | {args.encoder if args.arch != 'slots' else args.extractor} | {B} | {1e3 * nchw:.1f} | "
            f"{1e3 * cl:.1f} | {nchw / cl:.2f}x | {first[0]:.6f}, {first[1]:.6f} |",
            flush=True,
        )


def cswm_rows(repeats: int, slot_counts: list, batch: int, profile: bool) -> None:
    """cwm_plsm.py's slot model (--arch slots --no-plsm, and PLSM) against a re-statement of c-swm's modules as c-swm
    runs them, on the same weights and batch: one training step (forward, backward, Adam), interleaved, fp32."""
    import math
    import statistics
    import time

    import torch
    import torch.nn as nn
    from torch.utils.flop_counter import FlopCounterMode

    sys.path.insert(0, str(ROOT))
    import cwm_plsm as C

    class CswmRestated(nn.Module):
        """c-swm's EncoderCNNSmall, EncoderMLP (fc1, fc2, ln, fc3), TransitionGNN (explicit fully connected edge list
        of B K (K-1) edges, edge_mlp, node_mlp on [z, a, segment-sum of messages]) and contrastive_loss, written
        again from the fact sheet (../shared/reference/cwm.md, 2.3 and 2.5)."""

        def __init__(self, K, D, A, hidden=512):
            super().__init__()
            self.K, self.D, self.A = K, D, A
            self.obj_extractor = nn.Sequential(
                nn.Conv2d(3, hidden // 16, 10, stride=10),
                nn.BatchNorm2d(hidden // 16),
                nn.ReLU(),
                nn.Conv2d(hidden // 16, K, 1),
                nn.Sigmoid(),
            )
            self.fc1, self.fc2 = nn.Linear(25, hidden), nn.Linear(hidden, hidden)
            self.ln, self.fc3 = nn.LayerNorm(hidden), nn.Linear(hidden, D)
            self.edge_mlp = C.mlp(2 * D, hidden, hidden)
            self.node_mlp = C.mlp(D + A + hidden, D, hidden)
            self.edge_lists = {}

        def obj_encoder(self, objs):
            h = torch.relu(self.fc1(objs.view(-1, self.K, 25)))
            return self.fc3(torch.relu(self.ln(self.fc2(h))))

        def edge_list(self, B, device):  # c-swm's _get_edge_list_fully_connected, cached per batch size
            if B not in self.edge_lists:
                adj = torch.ones(self.K, self.K) - torch.eye(self.K)
                edges = adj.nonzero().repeat(B, 1)
                offset = torch.arange(0, B * self.K, self.K)[:, None].expand(B, self.K * (self.K - 1)).reshape(-1)
                self.edge_lists[B] = (edges + offset[:, None]).t().to(device)
            return self.edge_lists[B]

        def transition(self, states, action):
            B = states.shape[0]
            node_attr = states.reshape(-1, self.D)
            row, col = self.edge_list(B, states.device)
            edge_attr = self.edge_mlp(torch.cat([node_attr[row], node_attr[col]], dim=1))
            action_vec = torch.zeros(B, self.A * self.K).scatter_(1, action[:, None], 1).view(-1, self.A)
            node_attr = torch.cat([node_attr, action_vec], dim=-1)
            agg = node_attr.new_zeros(node_attr.shape[0], edge_attr.shape[1])  # unsorted_segment_sum
            agg.scatter_add_(0, row[:, None].expand(-1, edge_attr.shape[1]), edge_attr)
            return self.node_mlp(torch.cat([node_attr, agg], dim=1)).view(B, self.K, self.D)

        def energy(self, state, action, next_state, no_trans=False):
            diff = state - next_state if no_trans else state + self.transition(state, action) - next_state
            return 2.0 * diff.pow(2).sum(2).mean(1)  # 0.5 / sigma^2 with sigma = 0.5

        def loss(self, obs, action, next_obs, perm):
            state = self.obj_encoder(self.obj_extractor(obs))
            next_state = self.obj_encoder(self.obj_extractor(next_obs))
            pos = self.energy(state, action, next_state).mean()
            neg = torch.relu(1.0 - self.energy(state, action, state[perm], no_trans=True)).mean()
            return pos + neg

    def load_ours_into(ref, enc, tr):
        """c-swm's parameters from cwm_plsm's: the same layers, the node MLP's input columns reordered [z, m, a] ->
        [z, a, m]."""
        with torch.no_grad():
            ref.obj_extractor.load_state_dict(enc.cnn.state_dict())
            for mine, theirs in ((enc.mlp[0], ref.fc1), (enc.mlp[2], ref.fc2), (enc.mlp[3], ref.ln), (enc.mlp[5], ref.fc3)):
                theirs.load_state_dict(mine.state_dict())
            ref.edge_mlp.load_state_dict(tr.edge.state_dict())
            ref.node_mlp.load_state_dict(tr.dynamics.state_dict())
            D, H = ref.D, tr.edge[-1].out_features
            w = tr.dynamics[0].weight
            ref.node_mlp[0].weight.copy_(torch.cat([w[:, :D], w[:, D + H :], w[:, D : D + H]], 1))

    def peak_gflops(dtype, n=1024, reps=20) -> float:
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        for _ in range(3):
            a @ b
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9

    C.machine(torch.device("cpu"), bf16=False)  # prints the machine line
    peak = peak_gflops(torch.float32)
    print(f"fp32 matmul peak of this run (1024^2 @ 1024^2): {peak:.0f} GFLOP/s")
    print(f"\nmedians of {repeats} interleaved steps after 2 warm-up rounds, batch {batch}, fp32")
    print("| slots K | model | step ms | GFLOP per step | GFLOP/s (% of peak) | transitions/s | speed vs c-swm's |")
    print("|---|---|---|---|---|---|---|")
    for K in slot_counts:
        A, D = 4, 2  # c-swm's action_dim is per slot: the one-hot over A K actions, viewed as (K, A)
        obs8, nxt8 = (torch.randint(0, 256, (batch, 3, 50, 50), dtype=torch.uint8) for _ in range(2))
        obs, nxt = obs8.float() / 255, nxt8.float() / 255  # c-swm's HDF5 holds floats in [0, 1]
        act, perm = torch.randint(0, A * K, (batch,)), torch.randperm(batch)
        steps, losses = {}, {}
        for name, plsm in (("cwm_plsm slots --no-plsm", False), ("cwm_plsm slots PLSM", True)):
            torch.manual_seed(0)
            args = C.resolve_defaults(C.Args(env="shapes", arch="slots", num_objects=K, plsm=plsm))
            enc, tr = C.build_model(args, (3, 50, 50), A * K, torch.device("cpu"))
            opt = C.make_optimizer(enc, tr, args)

            def ours(enc=enc, tr=tr, opt=opt, args=args, obs8=obs8, nxt8=nxt8, act=act, perm=perm, K=K):
                terms, _, _ = C.step_losses(enc, tr, obs8, nxt8, act, perm, args, 2.0 / K)
                opt.zero_grad(set_to_none=True)
                loss = sum(terms.values())
                loss.backward()
                opt.step()
                return loss

            steps[name] = ours
            if not plsm:
                ref = CswmRestated(K, D, A)
                load_ours_into(ref, enc, tr)
                ref_opt = torch.optim.Adam(ref.parameters(), lr=args.learning_rate)

                def theirs(ref=ref, ref_opt=ref_opt, obs=obs, act=act, nxt=nxt, perm=perm):
                    loss = ref.loss(obs, act, nxt, perm)
                    ref_opt.zero_grad(set_to_none=True)
                    loss.backward()
                    ref_opt.step()
                    return loss

                losses["c-swm re-stated"] = theirs().item()  # first step on the same weights: the same loss
                losses["cwm_plsm slots --no-plsm"] = ours().item()
                if not math.isclose(*losses.values(), rel_tol=1e-5):  # a wrong weight mapping: no table to print
                    raise SystemExit(f"error: the two models' first-step losses differ: {losses}")
                steps["c-swm re-stated"] = theirs
        flops = {}
        for name, fn in steps.items():
            with FlopCounterMode(display=False) as counter:
                fn()
            flops[name] = counter.get_total_flops() / 1e9
        if profile:
            for name, fn in steps.items():
                with torch.profiler.profile() as prof:
                    for _ in range(3):
                        fn()
                print(f"\nprofile, {name}, K = {K} (3 steps):")
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
        times = {name: [] for name in steps}
        for i in range(repeats + 2):
            for name, fn in steps.items():
                t = time.perf_counter()
                fn()
                if i >= 2:
                    times[name].append(time.perf_counter() - t)
        med = {name: statistics.median(ts) for name, ts in times.items()}
        for name in steps:
            rate = flops[name] / med[name]
            print(
                f"| {K} | {name} | {1e3 * med[name]:.1f} | {flops[name]:.1f} | {rate:.0f} ({100 * rate / peak:.0f}%) | "
                f"{batch / med[name]:.0f} | {med['c-swm re-stated'] / med[name]:.2f}x |",
                flush=True,
            )
        print(
            f"first-step loss on the same weights and batch, K = {K}: cwm_plsm {losses['cwm_plsm slots --no-plsm']:.6f}, "
            f"c-swm re-stated {losses['c-swm re-stated']:.6f}"
        )


def python(code: str) -> list[float]:
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return [float(x) for x in out.split()]


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["datagen", "train", "eval", "checkpoint", "bf16", "cswm", "layout"])
    p.add_argument(
        "--repeats",
        type=int,
        default=20,
        help="bf16, cswm, layout: timed steps per variant (medians), after 2 warm-ups; train --bf16-too: rounds",
    )
    p.add_argument("--slots", type=int, nargs="+", default=[5, 9], help="cswm: the slot counts K (objects) to time")
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="cswm: the batch (default c-swm's 1024); layout: instead of each model's default batch",
    )
    p.add_argument(
        "--models",
        nargs="+",
        choices=["flat", "cubes", "pong"],
        default=["flat", "cubes", "pong"],
        help="layout: the models to time (flat: paper CNN on shapes; cubes: large extractor; pong: medium)",
    )
    p.add_argument("--profile", action="store_true", help="cswm: also print torch.profiler's top ops of each model")
    p.add_argument(
        "--bf16-too",
        action="store_true",
        help="train: also --bf16, the precisions' one-epoch runs taking turns --repeats times",
    )
    a = p.parse_args()
    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if a.what == "bf16":
        bf16_rows(a.repeats)
    elif a.what == "layout":
        layout_rows(a.repeats, a.models, a.batch_size)
    elif a.what == "cswm":
        cswm_rows(a.repeats, a.slots, a.batch_size or 1024, a.profile)
    elif a.what == "datagen":
        print("| dataset | train + eval episodes | time (s) | peak RSS (GiB) | cache on disk (MiB) |\n|---|---|---|---|---|")
        for name, counts in [("shapes", "1000 x 100 + 10000 x 10"), ("cubes", "1000 x 100 + 10000 x 10"),
                             ("pong", "1000 x 10 + 100 x 10"), ("spaceinvaders", "1000 x 10 + 100 x 10"),
                             ("dsprites", "1000 x 100 + 10000 x 10"), ("bouncing", "1000 x 20 + 1000 x 10")]:  # fmt: skip
            with tempfile.TemporaryDirectory() as d:
                seconds, rss = python(DATAGEN.format(root=str(ROOT), name=name, d=d))
                size = sum(f.stat().st_size for f in Path(d).iterdir()) / 2**20
            print(f"| {name} | {counts} | {seconds:.1f} | {rss:.2f} | {size:.0f} |", flush=True)
    elif a.what == "train":
        precisions = ([], ["--bf16"]) if a.bf16_too else ([],)
        rounds = a.repeats if a.bf16_too else 1
        both = " fp32 | bf16 | speedup (ratio of medians; median of per-round ratios)" if a.bf16_too else ""
        print(f"| encoder | batch | transitions/s{both} |")
        print("|---|---|---|" + ("---|---|" if a.bf16_too else ""))
        with tempfile.TemporaryDirectory() as d:
            for encoder, episodes in (("cnn", 60), ("small", 600)):
                sps = {i: [] for i in range(len(precisions))}
                for r in range(rounds):  # the precisions take turns, each run a fresh process on the cached data
                    for i, extra in enumerate(precisions):
                        run = Path(d) / f"{encoder}_{i}_{r}"
                        cmd = [
                            sys.executable,
                            str(ROOT / "cwm_plsm.py"),
                            "--env",
                            "shapes",
                            "--encoder",
                            encoder,
                            "--train-episodes",
                            str(episodes),
                            "--eval-episodes",
                            "100",
                            "--epochs",
                            "1",
                            "--data-dir",
                            d,
                            "--run-dir",
                            str(run),
                            *extra,
                        ]
                        subprocess.run(cmd, check=True, capture_output=True)
                        sps[i].append(json.loads((run / "summary.json").read_text())["sps"])
                med = [statistics.median(v) for v in sps.values()]
                row = f"| {encoder} | 512 | {med[0]:.0f} |"
                if a.bf16_too:
                    per_round = statistics.median(b / f for f, b in zip(sps[0], sps[1]))
                    row += f" {med[1]:.0f} | {med[1] / med[0]:.2f}x; {per_round:.2f}x |"
                print(row, flush=True)
    elif a.what == "checkpoint":  # the state --checkpoint-freq writes, at the default config (paper CNN, shapes)
        sys.path.insert(0, str(ROOT))
        import time
        from dataclasses import asdict

        import cwm_plsm as C

        args = C.resolve_defaults(C.Args(env="shapes"))
        enc, tr = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
        opt = C.make_optimizer(enc, tr, args)
        enc(torch.zeros(8, 3, 50, 50, dtype=torch.uint8)).pow(2).mean().backward()
        opt.step()  # so that Adam holds its moments
        state = {
            "args": asdict(args),
            "encoder": enc.state_dict(),
            "transition": tr.state_dict(),
            "optimizer": opt.state_dict(),
            "rng": C.rng_state(),
        }
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint.pt"
            t = time.perf_counter()
            C.save_checkpoint(path, state)
            print(f"checkpoint.pt (shapes, paper CNN): {path.stat().st_size / 2**20:.1f} MiB, {time.perf_counter() - t:.2f} s")
    else:
        print(
            "| model | evaluate(), 10,000 episodes, h = 1, 5, 10 (s) | ranking alone, 10,000 x 10,000 (s) "
            "| RSS with data (GiB) | peak RSS (GiB) |\n|---|---|---|---|---|"
        )
        with tempfile.TemporaryDirectory() as d:  # generated first, so that every row's peak is its evaluation's
            subprocess.run(
                [
                    sys.executable,
                    "-c",
                    f"import sys; sys.path.insert(0, {str(ROOT)!r}); import datasets; "
                    f"datasets.shapes(10000, 10, seed=2, data_dir={d!r})",
                ],
                check=True,
            )
            for arch, encoder, name in (
                ("flat", "cnn", "flat, cnn"),
                ("flat", "small", "flat, small"),
                ("slots", "cnn", "cswm-plsm: slots, 9 x 2, small extractor"),
            ):
                total, rank, rss0, rss = python(EVAL.format(root=str(ROOT), d=d, encoder=encoder, arch=arch))
                print(f"| {name} | {total:.1f} | {rank:.1f} | {rss0:.2f} | {rss:.2f} |", flush=True)
