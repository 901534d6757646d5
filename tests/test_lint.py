import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT


def test_ruff_passes():
    # the ruff of this interpreter's environment (a dev dependency), found even when the venv is not activated
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    assert ruff is not None, "ruff is not installed: pip install -e '.[dev]' installs it"
    for command in (["check", "."], ["format", "--check", "."]):
        proc = subprocess.run([ruff, *command], cwd=ROOT, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
