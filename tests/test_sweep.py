import json
import os
import shlex
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import tyro
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import sweep as S

# A stand-in for the Python interpreter: it "runs" a script by recording its argv and writing summary.json into
# --run-dir (or failing when the flags ask it to), so the pool and the SLURM array are tested without training.
FAKE_PYTHON = """#!{python}
import json, sys
from pathlib import Path
argv = sys.argv[1:]
run_dir = Path(argv[argv.index("--run-dir") + 1])
with open({log!r}, "a") as f:
    f.write(" ".join(argv) + "\\n")
if "--fail" in argv:
    sys.exit(3)
run_dir.mkdir(parents=True, exist_ok=True)
(run_dir / "summary.json").write_text(json.dumps({{"resumed": "--resume" in argv}}))
"""


@pytest.fixture
def fake_python(tmp_path):
    log = tmp_path / "calls.log"
    path = tmp_path / "fakepython"
    path.write_text(FAKE_PYTHON.format(python=sys.executable, log=str(log)))
    path.chmod(0o755)
    return path, log


def calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def test_presets_expand_to_the_papers_grids():
    sizes = {
        "atari100k": 26 * 5 * 2,
        "dmc-tdmpc": 5 * 5 * 2,
        "distracting": 5 * 5 * 2,
        "cwm": 6 * 5 * 2,
        "cwm-slots": 10,
        "tiny": 4,
        "tiny-tdmpc": 4,
        "dmc-tdmpc2": 5 * 3 * 2,
        "walker-tdmpc2": 2,
        "tiny-tdmpc2": 4,
    }
    assert set(sizes) == set(S.PRESETS)
    for name, size in sizes.items():
        runs = S.expand(S.Args(preset=name))
        assert len(runs) == size and len({r.run_dir for r in runs}) == size, name
        assert {r.variant for r in runs} == {"plsm", "baseline"}
        assert {r.seed for r in runs} == set(range(1, S.PRESETS[name].num_seeds + 1))
    cwm = S.expand(S.Args(preset="cwm"))
    assert [r.env for r in cwm[::10]] == ["shapes", "cubes", "dsprites", "pong", "spaceinvaders", "bouncing"]
    dmc = {r.env for r in S.expand(S.Args(preset="dmc-tdmpc"))}
    assert dmc == {"acrobot-swingup", "finger-turn_hard", "quadruped-walk", "quadruped-run", "humanoid-walk"}
    assert {"hopper-stand", "walker-run", "finger-spin"} <= {r.env for r in S.expand(S.Args(preset="distracting"))}


def test_every_preset_command_parses_with_its_script_and_gets_the_papers_beta():
    """Each preset's flags are real flags of its script, and the script's defaults give the paper's beta."""
    import cwm_plsm
    import repo_plsm
    import spr_plsm
    import tdmpc2_plsm
    import tdmpc_plsm

    modules = {
        "cwm_plsm.py": cwm_plsm,
        "tdmpc_plsm.py": tdmpc_plsm,
        "spr_plsm.py": spr_plsm,
        "repo_plsm.py": repo_plsm,
        "tdmpc2_plsm.py": tdmpc2_plsm,
    }
    paper_beta = {"cwm_plsm.py": 0.1, "spr_plsm.py": 5.0, "repo_plsm.py": 1e-7, "tdmpc_plsm.py": 0.1, "tdmpc2_plsm.py": 0.1}
    for name in S.PRESETS:
        for run in S.expand(S.Args(preset=name)):
            assert run.argv[1] == run.script and run.argv[-2:] == ("--run-dir", run.run_dir)
            module = modules[run.script]
            args = tyro.cli(module.Args, args=list(run.argv[2:]))
            assert args.env == run.env and args.seed == run.seed and args.plsm == (run.variant == "plsm")
            if run.script in ("tdmpc_plsm.py", "tdmpc2_plsm.py"):
                args = module.resolve_defaults(args)
            expected = 0.001 if run.env == "humanoid-walk" else paper_beta[run.script]
            assert args.beta == expected, (name, run.env)
    assert set(S.ATARI_100K) == set(spr_plsm.GAMES) and len(S.ATARI_100K) == 26


def test_command_strings_and_run_dirs():
    args = S.Args(
        script="tdmpc_plsm.py",
        env_ids=["walker-walk", "cheetah-run"],
        num_seeds=2,
        start_seed=3,
        extra_flags="--total-timesteps 1000 --exp-name 'a b'",
        checkpoint_freq=500,
        python="python",
    )
    runs = S.expand(args)
    assert [r.command for r in runs][:3] == [
        "python tdmpc_plsm.py --env walker-walk --seed 3 --plsm --total-timesteps 1000 --exp-name 'a b' --checkpoint-freq "
        "500 --run-dir runs/sweeps/tdmpc_plsm/tdmpc_plsm/walker-walk__plsm__3",
        "python tdmpc_plsm.py --env walker-walk --seed 4 --plsm --total-timesteps 1000 --exp-name 'a b' --checkpoint-freq "
        "500 --run-dir runs/sweeps/tdmpc_plsm/tdmpc_plsm/walker-walk__plsm__4",
        "python tdmpc_plsm.py --env walker-walk --seed 3 --no-plsm --total-timesteps 1000 --exp-name 'a b' "
        "--checkpoint-freq 500 --run-dir runs/sweeps/tdmpc_plsm/tdmpc_plsm/walker-walk__baseline__3",
    ]
    assert [(r.env, r.variant, r.seed) for r in runs][3:] == [
        ("walker-walk", "baseline", 4),
        ("cheetah-run", "plsm", 3),
        ("cheetah-run", "plsm", 4),
        ("cheetah-run", "baseline", 3),
        ("cheetah-run", "baseline", 4),
    ]
    # a preset's parts can be overridden; --name names the folder
    runs = S.expand(S.Args(preset="atari100k", env_ids=["Pong"], num_seeds=1, variants=["baseline"], name="pong-only"))
    assert [r.run_dir for r in runs] == ["runs/sweeps/pong-only/spr_plsm/Pong__baseline__1"]
    assert "--no-plsm" in runs[0].argv and "--plsm" not in runs[0].argv


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(script="nope.py", env_ids=["x"]), "--script must be one of"),
        (dict(script="cwm_plsm.py"), "give --env-ids"),
        (dict(preset="tiny", num_seeds=0), "--num-seeds and --workers must be >= 1"),
        (dict(preset="tiny", extra_flags="--exp-name 'open"), "cannot parse --extra-flags"),
    ],
)
def test_bad_arguments(kw, message):
    with pytest.raises(SystemExit, match=message):
        S.expand(S.Args(**kw))


def test_status_skip_resume_and_stale_folders(tmp_path, capsys):
    args = S.Args(script="cwm_plsm.py", env_ids=["shapes"], num_seeds=4, variants=["plsm"], run_root=str(tmp_path))
    done, resume, stale, fresh = S.expand(args)
    Path(done.run_dir).mkdir(parents=True)
    Path(done.run_dir, "summary.json").write_text("{}")
    Path(done.run_dir, "checkpoint.pt").write_text("")  # a finished run with a checkpoint is still done
    Path(resume.run_dir).mkdir(parents=True)
    Path(resume.run_dir, "checkpoint.pt").write_text("")
    Path(stale.run_dir).mkdir(parents=True)
    Path(stale.run_dir, "events.out.tfevents.1").write_text("")
    assert [S.status(r) for r in (done, resume, stale, fresh)] == ["done", "resume", "todo", "todo"]
    assert S.launch_argv(resume) == resume.argv + ("--resume",) and S.launch_argv(stale) == stale.argv
    assert S.main(replace(args, dry_run=True)) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "sweep cwm_plsm: 4 runs, 1 done already, 3 to run (1 resumed from a checkpoint)"
    assert out[1:] == [shlex.join(resume.argv + ("--resume",)), stale.command, fresh.command]
    S.main(replace(args, dry_run=True, skip_done=False))
    assert len(capsys.readouterr().out.splitlines()) == 5
    assert S.set_aside(resume) is None and S.set_aside(fresh) is None  # nothing to move
    moved = S.set_aside(stale)
    assert moved == Path(stale.run_dir + ".incomplete-1") and (moved / "events.out.tfevents.1").exists()
    assert not Path(stale.run_dir).exists()


def test_local_pool_runs_skips_and_resumes(tmp_path, fake_python, capsys):
    python, log = fake_python
    args = S.Args(
        script="cwm_plsm.py",
        env_ids=["shapes", "cubes"],
        num_seeds=2,
        run_root=str(tmp_path / "runs"),
        python=str(python),
        workers=2,
    )
    runs = S.expand(args)
    Path(runs[1].run_dir).mkdir(parents=True)
    Path(runs[1].run_dir, "checkpoint.pt").write_text("")
    assert S.main(args) == 0
    assert len(calls(log)) == 8 and all(Path(r.run_dir, "summary.json").is_file() for r in runs)
    assert [json.loads(Path(r.run_dir, "summary.json").read_text())["resumed"] for r in runs[:3]] == [False, True, False]
    assert Path(runs[0].run_dir, "sweep.log").read_text().startswith(shlex.join(runs[0].argv))
    assert S.main(args) == 0 and len(calls(log)) == 8  # a re-launch finds every run done
    assert "8 runs, 8 done already, 0 to run" in capsys.readouterr().out
    failing = replace(args, env_ids=["pong"], extra_flags="--fail", num_seeds=1, variants=["plsm"])
    assert S.main(failing) == 1 and "failed: " in capsys.readouterr().out


def test_slurm_array_script(tmp_path, fake_python):
    python, log = fake_python
    args = S.Args(
        preset="tiny",
        num_seeds=3,
        run_root=str(tmp_path / "runs"),
        python=str(python),
        slurm=True,
        slurm_max_parallel=2,
        slurm_partition="gpu",
        slurm_setup="export PLSM_SWEEP_TEST=1; true",
        slurm_extra=["--account=abc", "qos=normal"],
    )
    runs = S.expand(args)
    assert S.main(args) == 0
    path = tmp_path / "runs" / "tiny" / "slurm" / "sweep.sbatch"
    text = path.read_text()
    assert "#SBATCH --array=0-5%2\n" in text and "#SBATCH --partition=gpu\n" in text and "#SBATCH --gres=gpu:1\n" in text
    assert "#SBATCH --account=abc\n#SBATCH --qos=normal\n" in text and "export PLSM_SWEEP_TEST=1\ntrue\n" in text
    commands = text.split("COMMANDS=(\n")[1].split("\n)\n")[0].splitlines()
    assert [shlex.split(line)[0] for line in commands] == [r.command for r in runs]  # one command per index, in order
    assert subprocess.run(["bash", "-n", str(path)]).returncode == 0
    # run array tasks as SLURM would (no SLURM needed): task 4 fresh, task 1 resumed from its checkpoint, task 0 done
    Path(runs[1].run_dir).mkdir(parents=True)
    Path(runs[1].run_dir, "checkpoint.pt").write_text("")
    Path(runs[0].run_dir).mkdir(parents=True)
    Path(runs[0].run_dir, "summary.json").write_text("{}")
    for task in (4, 1, 0):
        env = {**os.environ, "SLURM_ARRAY_TASK_ID": str(task), "SLURM_JOB_ID": "7", "PATH": os.environ["PATH"]}
        proc = subprocess.run(["bash", str(path)], env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = calls(log)
    assert lines == [shlex.join(runs[4].argv[1:]), shlex.join(runs[1].argv[1:] + ("--resume",))]
    # with nothing left to do no script is written; an empty array is refused
    with pytest.raises(ValueError):
        S.slurm_script([], args, "tiny")
