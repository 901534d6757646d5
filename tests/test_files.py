"""Every script refuses the other four scripts' files with one line: their real checkpoint.pt and model.pt, given to
--eval-only --checkpoint and found by --resume in a run dir, give `<script>: error: <flag> <path>: made by <other>,
not <script>`, a non-zero exit, no traceback, and nothing written.

Each script's own tests walk its other path flags (missing, directory, empty, corrupt files, unwritable run dirs);
this file holds what needs all five scripts: one tiny run of each, made once per session.
"""

import importlib
import shutil

import pytest
import test_cwm
import test_repo
import test_spr
import test_tdmpc
import test_tdmpc2

SCRIPTS = ("cwm_plsm.py", "tdmpc_plsm.py", "spr_plsm.py", "repo_plsm.py", "tdmpc2_plsm.py")
# each script's tiny test run, checkpointing once before its end
TINY = {
    "cwm_plsm.py": ["--env", "shapes", *test_cwm.TINY, "--checkpoint-freq", "1"],
    "tdmpc_plsm.py": [*test_tdmpc.TINY, "--checkpoint-freq", "1200"],
    "spr_plsm.py": [*test_spr.TINY, "--checkpoint-freq", "160"],
    "repo_plsm.py": [*test_repo.TINY, "--background", "none", "--checkpoint-freq", "120"],
    "tdmpc2_plsm.py": [*test_tdmpc2.TINY, "--checkpoint-freq", "200"],
}


@pytest.fixture(scope="session")
def real_files(run_script, tmp_path_factory) -> dict:
    """script -> the run dir of one tiny run with --save-model: its checkpoint.pt and model.pt"""
    runs = {}
    for script, flags in TINY.items():
        runs[script] = tmp_path_factory.mktemp(script[:-3]) / "run"
        run_script(script, *flags, "--save-model", "--run-dir", str(runs[script]))
        assert {"checkpoint.pt", "model.pt", "summary.json"} <= {p.name for p in runs[script].iterdir()}, script
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("reader", SCRIPTS)
def test_other_scripts_files_are_refused_in_process(reader, real_files):
    """read_checkpoint, the one reader of every script's --checkpoint and --resume, on the other scripts' files."""
    module = importlib.import_module(reader[:-3])
    for maker, run_dir in real_files.items():
        for name in ("checkpoint.pt", "model.pt"):
            path = run_dir / name
            if maker == reader:
                assert isinstance(module.read_checkpoint(path, "--checkpoint", ("args",)), dict)
                continue
            with pytest.raises(SystemExit) as err:
                module.read_checkpoint(path, "--checkpoint", ("args",))
            assert str(err.value) == f"{reader}: error: --checkpoint {path}: made by {maker}, not {reader}"


@pytest.mark.slow
# the command line for the pair a first-hour user mixed up (the in-process test above covers every pair)
@pytest.mark.parametrize("reader,maker", [("tdmpc_plsm.py", "tdmpc2_plsm.py"), ("tdmpc2_plsm.py", "tdmpc_plsm.py")])
def test_other_scripts_files_are_refused_from_the_command_line(reader, maker, real_files, run_script, tmp_path):
    model = real_files[maker] / "model.pt"
    proc = run_script(reader, "--eval-only", "--checkpoint", str(model), "--run-dir", str(tmp_path / "e"), check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == f"{reader}: error: --checkpoint {model}: made by {maker}, not {reader}"
    assert not (tmp_path / "e").exists()
    run_dir = tmp_path / "resume"
    run_dir.mkdir()
    shutil.copy(real_files[maker] / "checkpoint.pt", run_dir)
    proc = run_script(reader, *TINY[reader], "--resume", "--run-dir", str(run_dir), check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    ckpt = run_dir / "checkpoint.pt"
    assert proc.stderr.strip().splitlines()[-1] == f"{reader}: error: --resume {ckpt}: made by {maker}, not {reader}"
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]  # nothing written beside it
