"""Launch a grid of runs: script x env x seed x {plsm, baseline} x extra flags, on a local worker pool or as a SLURM
job array. Modelled on CleanRL's cleanrl_utils/benchmark.py (tyro CLI, --env-ids, --num-seeds, --workers).

Every run gets an explicit, deterministic --run-dir, {run_root}/{name}/{script stem}/{env}__{plsm|baseline}__{seed}, so
a re-launch skips the runs whose summary.json exists, resumes (--resume) the runs that left a checkpoint.pt, and starts
the rest again. Paths are relative to the repository root, where the commands run.

    python benchmarks/sweep.py --preset tiny                        # 4 small CPU runs, a few minutes in all
    python benchmarks/sweep.py --preset atari100k --dry-run         # print the 260 commands
    python benchmarks/sweep.py --preset dmc-tdmpc --workers 2       # two runs at a time on this machine
    python benchmarks/sweep.py --preset cwm --slurm --slurm-setup "source .venv/bin/activate"   # writes an sbatch array
    python benchmarks/sweep.py --script tdmpc_plsm.py --env-ids walker-walk cheetah-run --num-seeds 3 \\
        --extra-flags="--total-timesteps 500000"
"""

import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from string import Template
from typing import Literal

import tyro

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("cwm_plsm.py", "tdmpc_plsm.py", "spr_plsm.py", "repo_plsm.py", "tdmpc2_plsm.py")
VARIANT_FLAG = {"plsm": "--plsm", "baseline": "--no-plsm"}


@dataclass(frozen=True)
class Preset:
    script: str
    env_ids: tuple[str, ...]
    num_seeds: int
    flags: str = ""
    about: str = ""


ATARI_100K = ("Alien", "Amidar", "Assault", "Asterix", "BankHeist", "BattleZone", "Boxing", "Breakout", "ChopperCommand",
              "CrazyClimber", "DemonAttack", "Freeway", "Frostbite", "Gopher", "Hero", "Jamesbond", "Kangaroo", "Krull",
              "KungFuMaster", "MsPacman", "Pong", "PrivateEye", "Qbert", "RoadRunner", "Seaquest", "UpNDown")  # fmt: skip
# The paper's grids. Every other setting is the script's default, which is the paper's (beta included: 5 for SPR,
# 0.1 for TD-MPC and 0.001 for humanoid-walk, 1e-7 for RePo, 0.1 for CWM).
PRESETS = {
    "atari100k": Preset("spr_plsm.py", ATARI_100K, 5, about="Sec. 3.3 / Fig. 4 / App. I: 26 games x 5 seeds, SPR vs SPR+PLSM"),
    "dmc-tdmpc": Preset(
        "tdmpc_plsm.py",
        ("acrobot-swingup", "finger-turn_hard", "quadruped-walk", "quadruped-run", "humanoid-walk"),
        5,
        about="Sec. 3.1 / Fig. 3A: 5 DMC tasks x 5 seeds x 1M env steps, TD-MPC vs TD-MPC+PLSM",
    ),
    "distracting": Preset(
        "repo_plsm.py",
        ("hopper-stand", "walker-run", "finger-spin", "walker-walk", "cheetah-run"),
        5,
        about="Sec. 3.2 / Fig. 3B: the paper names hopper-stand, walker-run and finger-spin; walker-walk and cheetah-run "
        "stand in for the two unnamed tasks. Backgrounds: the script's default (procedural); the paper's DAVIS videos "
        'need --extra-flags="--background davis --background-dir PATH"',
    ),
    "cwm": Preset(
        "cwm_plsm.py",
        ("shapes", "cubes", "dsprites", "pong", "spaceinvaders", "bouncing"),
        5,
        about="Sec. 4 / Fig. 5: 6 datasets x 5 seeds, CWM vs PLSM, Hits@1 and MRR at horizons 1, 5, 10; bouncing is the "
        'action-free stand-in for MOVi-E (use --env-ids ... movi --extra-flags="--movi-dir PATH" for the real one)',
    ),
    "cwm-slots": Preset("cwm_plsm.py", ("cubes",), 5, "--arch slots", about="App. H table: C-SWM vs C-SWM+PLSM on cubes 9"),
    "tiny": Preset(
        "cwm_plsm.py",
        ("shapes",),
        2,
        "--num-objects 3 --encoder small --epochs 4 --train-episodes 20 --eval-episodes 200 --batch-size 128 "
        "--hidden-dim 64 --no-cuda",
        about="a CPU try-out of the pipeline (too short to show PLSM's effect): CWM vs PLSM on a 3-object shapes world, "
        "2 seeds, about 20-30 s of CPU time a run",
    ),
    "tiny-tdmpc": Preset(
        "tdmpc_plsm.py",
        ("cartpole-swingup",),
        2,
        "--total-timesteps 3200 --learning-starts 800 --episode-length 400 --eval-freq 1600 --eval-episodes 1 "
        "--batch-size 32 --num-samples 32 --num-elites 8 --iterations 2 --mlp-dim 64 --enc-dim 32 --latent-dim 16 --no-cuda",
        about="a CPU try-out of the DMC path: TD-MPC vs TD-MPC+PLSM on cartpole-swingup for 3200 env steps, 2 seeds",
    ),
    # not in the paper: PLSM on TD-MPC2 (tdmpc2_plsm.py), on the paper's TD-MPC tasks and on issue 17's check
    "dmc-tdmpc2": Preset(
        "tdmpc2_plsm.py",
        ("acrobot-swingup", "finger-turn_hard", "quadruped-walk", "quadruped-run", "humanoid-walk"),
        3,
        about="not in the paper: TD-MPC2 vs TD-MPC2+PLSM on the paper's 5 TD-MPC tasks x 3 seeds x 1M env steps",
    ),
    "walker-tdmpc2": Preset(
        "tdmpc2_plsm.py",
        ("walker-walk",),
        1,
        "--total-timesteps 100000 --eval-freq 10000 --checkpoint-freq 10000",
        about="TD-MPC2 vs TD-MPC2+PLSM on walker-walk to 100k env steps (the reference reaches about 962); on a CPU add "
        '--extra-flags="--model-size 1"',
    ),
    "tiny-tdmpc2": Preset(
        "tdmpc2_plsm.py",
        ("cartpole-swingup",),
        2,
        "--total-timesteps 400 --learning-starts 100 --episode-length 100 --eval-freq 200 --eval-episodes 1 "
        "--batch-size 16 --num-samples 32 --num-elites 8 --num-pi-trajs 4 --iterations 2 --mlp-dim 32 --enc-dim 16 "
        "--latent-dim 16 --no-cuda",
        about="a CPU try-out of TD-MPC2 vs TD-MPC2+PLSM on cartpole-swingup for 400 env steps, 2 seeds",
    ),
}

SBATCH_TEMPLATE = """#!/bin/bash
#SBATCH --job-name=$job_name
#SBATCH --array=0-$last_index$throttle
#SBATCH --output=$log_dir/%A_%a.out
#SBATCH --error=$log_dir/%A_%a.out
#SBATCH --time=$time
#SBATCH --cpus-per-task=$cpus
#SBATCH --mem=$mem
$gpu_line$partition_line$extra_lines
# Written by benchmarks/sweep.py: one array index per run. A task whose run already wrote summary.json exits at once,
# one that left a checkpoint.pt continues it with --resume, and an unfinished folder without one is moved aside, so
# the same array can be submitted again.
set -euo pipefail
cd $root
$setup
RUN_DIRS=(
$run_dirs
)
COMMANDS=(
$commands
)
RUN_DIR=$${RUN_DIRS[$$SLURM_ARRAY_TASK_ID]}
CMD=$${COMMANDS[$$SLURM_ARRAY_TASK_ID]}
if [ -f "$$RUN_DIR/summary.json" ]; then echo "done already: $$RUN_DIR"; exit 0; fi
if [ -f "$$RUN_DIR/checkpoint.pt" ]; then CMD="$$CMD --resume"
elif [ -e "$$RUN_DIR" ]; then mv "$$RUN_DIR" "$$RUN_DIR.incomplete-$$SLURM_JOB_ID"; fi
echo "$$CMD"
eval "$$CMD"
"""


@dataclass
class Args:
    preset: (
        Literal[
            "atari100k",
            "dmc-tdmpc",
            "distracting",
            "cwm",
            "cwm-slots",
            "tiny",
            "tiny-tdmpc",
            "dmc-tdmpc2",
            "walker-tdmpc2",
            "tiny-tdmpc2",
        ]
        | None
    ) = None
    """a named grid (see PRESETS); --script, --env-ids, --num-seeds and --extra-flags override its parts"""
    script: str | None = None
    """the script to run: cwm_plsm.py, tdmpc_plsm.py, spr_plsm.py, repo_plsm.py or tdmpc2_plsm.py (default: the preset's)"""
    env_ids: list[str] | None = None
    """the values of --env to sweep (default: the preset's)"""
    num_seeds: int | None = None
    """seeds per env and variant (default: the preset's)"""
    start_seed: int = 1
    """the first seed; seeds are start_seed, ..., start_seed + num_seeds - 1"""
    variants: list[Literal["plsm", "baseline"]] = field(default_factory=lambda: ["plsm", "baseline"])
    """plsm passes --plsm, baseline passes --no-plsm"""
    extra_flags: str | None = None
    """flags appended to every command, written with "=" since they start with a dash: --extra-flags="--total-timesteps 500000"
    (default: the preset's)"""
    checkpoint_freq: int = 0
    """if > 0, pass --checkpoint-freq N to every run so an interrupted run is resumed by the next launch"""
    name: str | None = None
    """the sweep's folder under --run-root (default: the preset's name, else the script's stem)"""
    run_root: str = "runs/sweeps"
    """the folder of all sweeps, relative to the repository root unless absolute"""
    python: str = sys.executable
    """the Python interpreter of the commands"""
    workers: int = 1
    """runs at a time on this machine"""
    threads_per_run: int | None = None
    """OMP_NUM_THREADS of each local run (default: CPU cores / workers when --workers > 1, else unset)"""
    dry_run: bool = False
    """only print the commands (the runs still to do; all of them with --no-skip-done)"""
    skip_done: bool = True
    """skip runs whose summary.json exists"""
    slurm: bool = False
    """write a SLURM job-array script ({run_root}/{name}/slurm/sweep.sbatch) instead of running locally"""
    slurm_submit: bool = False
    """with --slurm, also submit the script with sbatch"""
    slurm_template: str | None = None
    """a file to use instead of the built-in sbatch template (same $placeholders; see SBATCH_TEMPLATE)"""
    slurm_partition: str | None = None
    """#SBATCH --partition"""
    slurm_gpus: int = 1
    """GPUs per run (#SBATCH --gres=gpu:N; 0 for none)"""
    slurm_cpus: int = 4
    """#SBATCH --cpus-per-task"""
    slurm_mem: str = "32G"
    """#SBATCH --mem"""
    slurm_time: str = "12:00:00"
    """#SBATCH --time, per run"""
    slurm_max_parallel: int = 0
    """at most this many array tasks at once (the %N of --array; 0: no limit)"""
    slurm_setup: str = ""
    """shell lines run before each command, e.g. "source .venv/bin/activate" ("; " separates lines)"""
    slurm_extra: list[str] = field(default_factory=list)
    """extra #SBATCH options, e.g. --slurm-extra account=abc qos=normal (the leading -- may be left out)"""


@dataclass(frozen=True)
class Run:
    script: str
    env: str
    variant: str
    seed: int
    run_dir: str
    argv: tuple[str, ...]

    @property
    def command(self) -> str:
        return shlex.join(self.argv)


def resolve(args: Args) -> tuple[str, tuple[str, ...], int, str, str]:
    """Script, env ids, number of seeds, extra flags and sweep name: the CLI's values, else the preset's."""
    preset = PRESETS[args.preset] if args.preset else None
    script = args.script or (preset.script if preset else None)
    env_ids = tuple(args.env_ids) if args.env_ids else (preset.env_ids if preset else ())
    num_seeds = args.num_seeds if args.num_seeds is not None else (preset.num_seeds if preset else 1)
    extra = args.extra_flags if args.extra_flags is not None else (preset.flags if preset else "")
    problems = []
    if script not in SCRIPTS:
        problems.append(f"--script must be one of {', '.join(SCRIPTS)} (or give --preset), got {script}")
    if not env_ids:
        problems.append("give --env-ids (or a --preset)")
    if num_seeds < 1 or args.workers < 1 or not args.variants:
        problems.append("--num-seeds and --workers must be >= 1 and --variants non-empty")
    if args.checkpoint_freq < 0:
        problems.append(f"--checkpoint-freq must be >= 0, got {args.checkpoint_freq}")
    try:
        shlex.split(extra)
    except ValueError as e:
        problems.append(f"cannot parse --extra-flags {extra!r}: {e}")
    if problems:
        raise SystemExit("sweep.py: error: " + "; ".join(problems))
    name = args.name or args.preset or Path(script).stem
    return script, env_ids, num_seeds, extra, name


def expand(args: Args) -> list[Run]:
    """The grid, in the order env, variant, seed (the order of the SLURM array's indices)."""
    script, env_ids, num_seeds, extra, name = resolve(args)
    extra_argv = shlex.split(extra)
    if args.checkpoint_freq:
        extra_argv += ["--checkpoint-freq", str(args.checkpoint_freq)]
    runs = []
    for env in env_ids:
        for variant in args.variants:
            for seed in range(args.start_seed, args.start_seed + num_seeds):
                run_dir = str(Path(args.run_root, name, Path(script).stem, f"{env}__{variant}__{seed}"))
                argv = (
                    args.python,
                    script,
                    "--env",
                    env,
                    "--seed",
                    str(seed),
                    VARIANT_FLAG[variant],
                    *extra_argv,
                    "--run-dir",
                    run_dir,
                )
                runs.append(Run(script, env, variant, seed, run_dir, argv))
    return runs


def run_path(run: Run) -> Path:
    return ROOT / run.run_dir  # an absolute run_dir stays as it is


def status(run: Run) -> Literal["done", "resume", "todo"]:
    """done: summary.json exists; resume: a checkpoint.pt and no summary.json; todo: anything else."""
    path = run_path(run)
    if (path / "summary.json").is_file():
        return "done"
    if (path / "checkpoint.pt").is_file():
        return "resume"
    return "todo"


def launch_argv(run: Run) -> tuple[str, ...]:
    """The command to launch now: with --resume when the run left a checkpoint."""
    return run.argv + ("--resume",) if status(run) == "resume" else run.argv


def set_aside(run: Run) -> Path | None:
    """Move an unfinished run's folder without a checkpoint to {run_dir}.incomplete-N, so its logs stay readable and a
    fresh start does not mix two runs' TensorBoard files; returns the new path."""
    path = run_path(run)
    if not path.exists() or status(run) != "todo":
        return None
    n = 1
    while path.with_name(f"{path.name}.incomplete-{n}").exists():
        n += 1
    target = path.with_name(f"{path.name}.incomplete-{n}")
    shutil.move(str(path), target)
    return target


def execute(run: Run, threads: int | None) -> tuple[Run, int, float]:
    set_aside(run)
    argv = launch_argv(run)
    path = run_path(run)
    path.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    start = time.time()
    with open(path / "sweep.log", "a") as log:
        log.write(shlex.join(argv) + "\n")
        log.flush()
        rc = subprocess.run(argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    return run, rc, time.time() - start


def slurm_script(runs: list[Run], args: Args, name: str) -> str:
    """The text of a job array with one index per run (in the order of `runs`)."""
    if not runs:
        raise ValueError("no runs to put in a SLURM array")
    template = Path(args.slurm_template).read_text() if args.slurm_template else SBATCH_TEMPLATE
    log_dir = Path(args.run_root, name, "slurm", "logs")
    setup = "\n".join(line.strip() for line in args.slurm_setup.split(";") if line.strip())
    return Template(template).substitute(
        job_name=f"plsm-{name}",
        last_index=len(runs) - 1,
        throttle=f"%{args.slurm_max_parallel}" if args.slurm_max_parallel > 0 else "",
        log_dir=shlex.quote(str(log_dir)),
        time=args.slurm_time,
        cpus=args.slurm_cpus,
        mem=args.slurm_mem,
        gpu_line=f"#SBATCH --gres=gpu:{args.slurm_gpus}\n" if args.slurm_gpus > 0 else "",
        partition_line=f"#SBATCH --partition={args.slurm_partition}\n" if args.slurm_partition else "",
        extra_lines="".join(f"#SBATCH {opt if opt.startswith('-') else '--' + opt}\n" for opt in args.slurm_extra),
        root=shlex.quote(str(ROOT)),
        setup=setup,
        run_dirs="\n".join(f"  {shlex.quote(r.run_dir)}" for r in runs),
        commands="\n".join(f"  {shlex.quote(r.command)}" for r in runs),
    )


def write_slurm(runs: list[Run], args: Args, name: str) -> Path:
    path = ROOT / args.run_root / name / "slurm" / "sweep.sbatch"
    (path.parent / "logs").mkdir(parents=True, exist_ok=True)
    path.write_text(slurm_script(runs, args, name))
    path.chmod(0o755)
    return path


def main(args: Args) -> int:
    runs = expand(args)
    name = resolve(args)[4]
    todo = [r for r in runs if not (args.skip_done and status(r) == "done")]
    n_resume = sum(status(r) == "resume" for r in todo)
    if args.preset:
        print(f"preset {args.preset}: {PRESETS[args.preset].about}")
    print(
        f"sweep {name}: {len(runs)} runs, {len(runs) - len(todo)} done already, {len(todo)} to run "
        f"({n_resume} resumed from a checkpoint)"
    )
    if args.dry_run:
        for r in todo:
            print(shlex.join(launch_argv(r)))
        return 0
    if not todo:
        return 0
    if args.slurm:
        path = write_slurm(todo, args, name)
        print(f"wrote {path} ({len(todo)} array tasks); submit it with: sbatch {path}")
        if args.slurm_submit:
            if shutil.which("sbatch") is None:
                raise SystemExit(
                    "sweep.py: error: --slurm-submit needs sbatch on PATH; the script is written, submit it later"
                )
            return subprocess.run(["sbatch", str(path)], cwd=ROOT).returncode
        return 0
    threads = args.threads_per_run
    if threads is None and args.workers > 1:
        threads = max(1, (os.cpu_count() or 1) // args.workers)
    start, failed = time.time(), []
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(execute, r, threads) for r in todo]
        for i, future in enumerate(as_completed(futures), 1):
            run, rc, wall = future.result()
            print(f"[{i}/{len(todo)}] {'ok' if rc == 0 else f'FAILED ({rc})'} {wall:.0f}s {run.run_dir}", flush=True)
            if rc != 0:
                failed.append(run)
    print(f"sweep {name}: {len(todo) - len(failed)} of {len(todo)} runs finished in {time.time() - start:.0f}s")
    for run in failed:
        print(f"  failed: {run.command}  (log: {Path(run.run_dir, 'sweep.log')})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
