"""Speed and memory of cwm_plsm.py and datasets.py on this machine; prints figures, asserts nothing.

    python benchmarks/cwm_benchmarks.py datagen    # generation time, peak memory and disk size of each default dataset
    python benchmarks/cwm_benchmarks.py train      # training throughput (transitions/s), paper CNN and small extractor
    python benchmarks/cwm_benchmarks.py eval       # evaluation time and peak memory at 10,000 eval episodes, flat
                                                   # models and the 9-slot C-SWM (PLSM) model
    python benchmarks/cwm_benchmarks.py checkpoint # checkpoint.pt size and write time at the default config
    python benchmarks/cwm_benchmarks.py bf16       # one training step (forward, backward, Adam) fp32 against --bf16,
                                                   # interleaved in one process, medians of --repeats, paper CNN,
                                                   # small extractor and the 9-slot C-SWM, batch 512 / 1024

Each measurement but bf16 runs in a fresh subprocess (peak RSS is that process's own) with a fresh data cache. bf16
pays off only where the CPU has bfloat16 matrix units (AMX, `amx_bf16` in /proc/cpuinfo); on AVX2 or plain AVX-512
it is emulated and slower than fp32, and the machine line the benchmark prints says which this was.
"""

import argparse
import json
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

    print(f"machine: {C.machine(torch.device('cpu'))}")
    print("| model | batch | fp32 step (ms) | bf16 step (ms) | transitions/s fp32 | bf16 | speedup |")
    print("|---|---|---|---|---|---|---|")
    for name, kw in (("flat, paper CNN", dict(encoder="cnn")), ("flat, small extractor", dict(encoder="small")),
                     ("cswm-plsm, 9 slots", dict(arch="slots"))):  # fmt: skip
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
        print(f"| {name} | {B} | {1e3 * fp32:.1f} | {1e3 * bf:.1f} | {B / fp32:.0f} | {B / bf:.0f} | {fp32 / bf:.2f}x |",
              flush=True)  # fmt: skip


def python(code: str) -> list[float]:
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return [float(x) for x in out.split()]


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["datagen", "train", "eval", "checkpoint", "bf16"])
    p.add_argument("--repeats", type=int, default=20, help="bf16: timed steps per precision (medians), after 2 warm-ups")
    a = p.parse_args()
    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if a.what == "bf16":
        bf16_rows(a.repeats)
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
        print("| encoder | batch | transitions/s |\n|---|---|---|")
        with tempfile.TemporaryDirectory() as d:
            for encoder, episodes in (("cnn", 60), ("small", 600)):
                run = Path(d) / encoder
                subprocess.run([sys.executable, str(ROOT / "cwm_plsm.py"), "--env", "shapes", "--encoder", encoder,
                                "--train-episodes", str(episodes), "--eval-episodes", "100", "--epochs", "1",
                                "--data-dir", d, "--run-dir", str(run)], check=True, capture_output=True)  # fmt: skip
                sps = json.loads((run / "summary.json").read_text())["sps"]
                print(f"| {encoder} | 512 | {sps:.0f} |", flush=True)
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
        state = {"args": asdict(args), "encoder": enc.state_dict(), "transition": tr.state_dict(),
                 "optimizer": opt.state_dict(), "rng": C.rng_state()}  # fmt: skip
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
            subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(ROOT)!r}); import datasets; "
                            f"datasets.shapes(10000, 10, seed=2, data_dir={d!r})"], check=True)  # fmt: skip
            for arch, encoder, name in (("flat", "cnn", "flat, cnn"), ("flat", "small", "flat, small"),
                                        ("slots", "cnn", "cswm-plsm: slots, 9 x 2, small extractor")):  # fmt: skip
                total, rank, rss0, rss = python(EVAL.format(root=str(ROOT), d=d, encoder=encoder, arch=arch))
                print(f"| {name} | {total:.1f} | {rank:.1f} | {rss0:.2f} | {rss:.2f} |", flush=True)
