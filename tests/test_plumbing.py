"""The run plumbing is one idiom per concern, the same text in every script that has the concern (a fix made in one is
made in all), and those idioms behave alike in every script."""

import ast
import functools
import importlib
import signal
import sys

import pytest
from conftest import ROOT

SCRIPTS = ("tdmpc_plsm.py", "tdmpc2_plsm.py", "spr_plsm.py", "repo_plsm.py", "cwm_plsm.py")
SHARED = (
    "fail", "out_of_bounds", "read_checkpoint", "check_resume", "atomic_write", "save_checkpoint", "write_json",
    "make_run_dir", "stop_on_signals", "first_nonfinite", "stop_nonfinite", "Progress", "hms", "eta", "machine",
    "write_video", "plot_curve",
)  # fmt: skip
# The exceptions are where a script's guarantee needs more, each named with its reason.
DIFFERS = {
    ("repo_plsm.py", "atomic_write"): "keeps the suffix in the temporary name: OpenCV picks a video's container by it",
    ("repo_plsm.py", "write_video"): "upscales the 64x64 observations and writes through atomic_write",
    ("spr_plsm.py", "save_checkpoint"): "shows progress through a long torch.save and holds a stop signal during it",
    ("spr_plsm.py", "make_run_dir"): "also refuses a run dir whose summary.json, checkpoint.pt or videos are in the way",
    ("cwm_plsm.py", "Progress"): "also carries the run's ETA across the evaluation sets",
}


@functools.cache
def top_level_sources(script: str) -> dict:
    """name -> source lines of each top-level def and class of a script"""
    text = (ROOT / script).read_text()
    lines = text.splitlines()
    return {n.name: "\n".join(lines[n.lineno - 1 : n.end_lineno]) for n in ast.parse(text).body if hasattr(n, "name")}


@pytest.mark.parametrize("helper", SHARED)
def test_plumbing_idiom_is_one_text(helper):
    sources = {s: top_level_sources(s).get(helper) for s in SCRIPTS}
    same = {s: src for s, src in sources.items() if src is not None and (s, helper) not in DIFFERS}
    assert len(same) >= 2, f"{helper}: in fewer than two scripts ({sorted(same)})"
    first = next(iter(same))
    assert all(src == same[first] for src in same.values()), {s: src == same[first] for s, src in same.items()}
    for script, _ in filter(lambda key: key[1] == helper, DIFFERS):  # an exception must still be one
        assert sources[script] not in (None, same[first]), f"{script}'s {helper} is shared now: drop its DIFFERS entry"


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_stop_signal_says_how_to_resume(script, tmp_path, monkeypatch, capsys):
    """The one line of Ctrl-C / SIGTERM: no checkpoint yet (also under a --run-dir name too long to be made); the command
    that resumes from one; --eval-only has none."""
    module, name = importlib.import_module(script[:-3]), script
    monkeypatch.setattr(sys, "argv", [name, "--seed", "3", "--resume"])
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    lines = []
    try:
        cases = [
            (tmp_path / ("x" * 300), False, signal.SIGTERM),  # repo and cwm set theirs before they make the run dir
            (tmp_path, False, signal.SIGTERM),
            (tmp_path, True, signal.SIGINT),
            (tmp_path, False, signal.SIGINT),
        ]
        for run_dir, eval_only, sig in cases:
            module.stop_on_signals(run_dir, eval_only)
            with pytest.raises(SystemExit) as err:
                signal.raise_signal(sig)
            lines.append((err.value.code, capsys.readouterr().err))
            if run_dir == tmp_path:
                (tmp_path / "checkpoint.pt").write_bytes(b"")  # from the third case on, the run dir holds one
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    head = f"{name}: interrupted by"
    assert (ROOT / script).read_text().count("stop_on_signals(run_dir, args.eval_only)") == 1  # __main__ passes its flag
    assert lines == [
        (143, f"{head} SIGTERM; no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot be resumed\n"),
        (143, f"{head} SIGTERM; no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot be resumed\n"),
        (130, f"{head} SIGINT; --eval-only writes no checkpoint.pt: nothing to resume\n"),
        (
            130,
            f"{head} SIGINT; resume from {tmp_path / 'checkpoint.pt'} with: python {name} --seed 3 --run-dir {tmp_path} "
            "--resume\n",
        ),
    ]


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_run_dir_that_cannot_be_made_stops_in_one_line_and_leaves_nothing(script, tmp_path):
    """A name too long for the file system, under a folder make_run_dir creates first: one line, and that folder gone."""
    module, run_dir = importlib.import_module(script[:-3]), tmp_path / "made" / ("x" * 300) / "run"
    if script == "cwm_plsm.py":  # its argument check looks first, and leaves the name to make_run_dir
        assert module.path_problem(run_dir) is None
    with pytest.raises(SystemExit) as err:
        module.make_run_dir(run_dir, *([module.Args()] if script == "spr_plsm.py" else []))
    assert str(err.value) == f"{script}: error: --run-dir {run_dir}: cannot write to it (File name too long)"
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_new_run_does_not_overwrite_an_earlier_runs_checkpoint(script, tmp_path):
    """A --run-dir holding a checkpoint.pt: --resume continues it; a new training run stops in one line, before any
    work; without one (or with a name too long for the file system), --resume stops in one line too."""
    module = importlib.import_module(script[:-3])

    def problems(run_dir=tmp_path, **flags) -> str:
        args = module.Args(run_dir=str(run_dir), **flags)
        args = module.resolve_defaults(args) if hasattr(module, "resolve_defaults") else args
        try:
            module.check_args(args)
        except SystemExit as err:
            return str(err)
        return ""

    assert f"--resume needs --run-dir holding a checkpoint.pt (none in {tmp_path})" in problems(resume=True)
    too_long = tmp_path / ("x" * 300)  # a name the file system refuses: the same line, not an OSError traceback
    assert f"--resume needs --run-dir holding a checkpoint.pt (none in {too_long})" in problems(too_long, resume=True)
    assert "checkpoint.pt" not in problems()
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    new_run = problems()
    assert new_run.startswith(f"{script}: error: ") and new_run.endswith(
        f"--run-dir {tmp_path} holds a checkpoint.pt: resume it (--resume) or pick another --run-dir"
    ), new_run
    assert "checkpoint.pt" not in problems(resume=True)
