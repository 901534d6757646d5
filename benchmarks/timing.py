"""Timing helpers shared by the speed benchmarks (benchmarks/*_speed.py import it as a sibling file, so run them as
`python benchmarks/NAME.py`); the training scripts (*_plsm.py) never import it.

Every ratio a benchmark prints is taken within one run: the variants take turns (A, B, A, B, ...), so that the host's
drift hits all of them alike, and each figure is a median of the timed rounds after the warm-up rounds.
"""

import statistics
import tempfile
import time
from pathlib import Path

import torch


def timed(fn, device) -> float:
    """seconds of one fn(), the GPU's queue drained before and after"""
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t


def interleaved(calls: dict, repeats: int, device, warmup: int = 2) -> dict:
    """{name: fn} -> {name: [seconds of each timed round]}, the calls taking turns after `warmup` untimed rounds"""
    times = {name: [] for name in calls}
    for i in range(warmup + repeats):
        for name, fn in calls.items():
            t = timed(fn, device)
            if i >= warmup:
                times[name].append(t)
    return times


def medians(times: dict) -> dict:
    """{name: [seconds]} -> {name: median seconds}"""
    return {name: statistics.median(ts) for name, ts in times.items()}


def matmul_peaks(device, repeats: int = 20, n: int = 2048, bf16_too: bool = True) -> dict:
    """fp32 and bf16 (autocast, as --bf16 runs) matmul FLOP/s of an n x n product, interleaved in this run (bf16 NaN
    when skipped)"""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)

    def bf16():
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return a @ b

    peaks = medians(interleaved({"fp32": lambda: a @ b, **({"bf16": bf16} if bf16_too else {})}, repeats, device))
    return {"bf16": float("nan"), **{k: 2 * n**3 / v for k, v in peaks.items()}}


def checkpoint_write_figures(save_checkpoint, state: dict, label: str, episodes: int) -> None:
    """Print the size and write time of a checkpoint.pt written by a script's own save_checkpoint, with the replay
    buffer in state["buffer"] and without it (--no-checkpoint-buffer)."""
    with tempfile.TemporaryDirectory() as d:
        for buffer in (True, False):
            path = Path(d) / "checkpoint.pt"
            t = time.perf_counter()
            save_checkpoint(path, {**state, "buffer": state["buffer"] if buffer else None})
            dt = time.perf_counter() - t
            what = f"with the {episodes}-episode buffer" if buffer else "--no-checkpoint-buffer"
            print(f"{label} checkpoint.pt {what}: {path.stat().st_size / 2**20:.1f} MiB, written in {dt:.2f} s")
