import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# Headless MuJoCo rendering through Mesa on the CPU, set before any test imports dm_control: it picks its backend once
# per process, so the first import must get a working one whichever tests run, in whatever order.
for key, value in {"MUJOCO_GL": "egl", "EGL_PLATFORM": "surfaceless", "GALLIUM_DRIVER": "llvmpipe"}.items():
    os.environ.setdefault(key, value)


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    """One dataset cache for the whole session, so each tiny dataset is generated once."""
    return tmp_path_factory.mktemp("plsm_data")


@pytest.fixture(scope="session")
def run_script(data_dir):
    """Run a script as a user would, with the session's data cache; fail with its output if it fails."""

    def run(script: str, *flags: str, check: bool = True, timeout: int = 300) -> subprocess.CompletedProcess:
        # one intra-op thread: tiny runs gain nothing from two, and two thrash when the cores are shared
        env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir), "PYTHONUNBUFFERED": "1"}
        proc = subprocess.run(
            [sys.executable, str(ROOT / script), *flags], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )
        if check and proc.returncode != 0:
            raise AssertionError(f"{script} {' '.join(flags)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
        return proc

    return run


def check_machine(summary: dict) -> None:
    """summary.json names what picks the kernels (the CPU, torch's vector ISA, threads, torch): a seed reproduces a
    run's numbers only where these match, so a user comparing numbers must be able to see them."""
    import torch

    m = summary["machine"]
    assert set(m) == {"cpu", "isa", "cpu_capability", "threads", "torch", "gpu"}
    assert m["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and m["torch"] == torch.__version__
    assert isinstance(m["cpu"], str) and m["cpu"] and m["gpu"] is None
    assert set(m["isa"]) <= {"avx2", "avx512f", "avx512_bf16", "amx_bf16"}
    assert m["threads"] == int(os.environ.get("OMP_NUM_THREADS", "1"))  # what run_script gives its subprocesses
