"""Every numeric flag of every script has a declared valid range, next to its Args (the script's BOUNDS table), and a
value just outside that range, or a non-finite float, ends in one line `<script>: error: ...` naming the flag and a
non-zero exit, never a traceback or a silently wrong run.

The fields are read from the dataclasses, so a new numeric flag is covered without editing this file, and the test
fails while the flag has no declared range. `check_args` is called in-process (it is what the command line runs after
parsing); one subprocess per script shows the same from the shell.
"""

import dataclasses
import importlib
import math
import re
import subprocess
import sys
import types
import typing

import pytest
from conftest import ROOT

ALL_SCRIPTS = ("cwm_plsm.py", "tdmpc_plsm.py", "spr_plsm.py", "repo_plsm.py", "tdmpc2_plsm.py")
SCRIPTS = {name: importlib.import_module(name[:-3]) for name in ALL_SCRIPTS}


def numeric_fields(args_class) -> dict:
    """field name -> int or float, for every field typed int / float, optional or a tuple of them (bool is not numeric)"""
    hints, fields = typing.get_type_hints(args_class), {}
    for field in dataclasses.fields(args_class):
        kind = hints[field.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):
            kind = next((k for k in typing.get_args(kind) if k is not type(None)), None)
        if typing.get_origin(kind) is tuple:
            kind = typing.get_args(kind)[0]
        if kind in (int, float):
            fields[field.name] = kind
    return fields


def outside(interval: str, kind: type) -> list:
    """The values just outside an interval such as "(0, 1]", and for floats NaN and both infinities."""
    match = re.fullmatch(r"([\[(])(\S+), (\S+)([\])])", interval)
    assert match, f"{interval!r} is not an interval like '[0, inf)'"
    opening, low, high, closing = match[1], float(match[2]), float(match[3]), match[4]
    step_down = (lambda v: v - 1) if kind is int else (lambda v: math.nextafter(v, -math.inf))
    step_up = (lambda v: v + 1) if kind is int else (lambda v: math.nextafter(v, math.inf))
    values = []
    if math.isfinite(low):
        values.append(low if opening == "(" else step_down(low))
    if math.isfinite(high):
        values.append(high if closing == ")" else step_up(high))
    if kind is int:
        return [int(v) for v in values]
    return values + [math.nan, math.inf, -math.inf]


def cases():
    for script, module in SCRIPTS.items():
        for name, kind in numeric_fields(module.Args).items():
            yield pytest.param(script, name, kind, id=f"{script}:{name}")


def validate(module, args):
    """what the script runs on parsed arguments: its per-task defaults (where it has them), then check_args"""
    return module.check_args(module.resolve_defaults(args) if hasattr(module, "resolve_defaults") else args)


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_numeric_flag_has_a_declared_range(script):
    module = SCRIPTS[script]
    assert hasattr(module, "BOUNDS"), f"{script} declares no BOUNDS table next to its Args"
    fields = numeric_fields(module.Args)
    missing = sorted(set(fields) - set(module.BOUNDS))
    assert not missing, f"{script}: numeric flags without a declared range in BOUNDS: {missing}"
    assert not set(module.BOUNDS) - set(fields), f"{script}: BOUNDS names flags that are not numeric Args fields"
    validate(module, module.Args())  # the defaults themselves are in range: no SystemExit


@pytest.mark.parametrize("script, name, kind", list(cases()))
def test_values_outside_the_range_end_in_one_line(script, name, kind):
    module = SCRIPTS[script]
    values = outside(module.BOUNDS[name], kind) + ([-1, 2**32] if name == "seed" else [])
    assert values, f"{script}: --{name} has no value outside {module.BOUNDS[name]} to try"
    default = next(f.default for f in dataclasses.fields(module.Args) if f.name == name)
    for value in values:
        bad = (value,) if isinstance(default, tuple) else value
        with pytest.raises(SystemExit) as stop:
            validate(module, module.Args(**{name: bad}))
        message, flag = str(stop.value), "--" + name.replace("_", "-")
        assert message.startswith(f"{script}: error:") and "\n" not in message, message
        assert flag in message, f"{script} {flag} {value}: the error does not name the flag: {message}"


@pytest.mark.parametrize("script", SCRIPTS)
def test_docs_list_every_range(script):
    """The docs' flag-range table is the BOUNDS table, row for row."""
    docs = (ROOT / "docs" / script.replace(".py", ".md")).read_text()
    for name, interval in SCRIPTS[script].BOUNDS.items():
        row = f"| `--{name.replace('_', '-')}` | `{interval}` |"
        assert row in docs, f"docs/{script.replace('.py', '.md')} lacks the row {row}"


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_command_line_prints_one_line(script):
    """From the shell, a negative seed and a NaN learning rate end in one line that names both, without a traceback."""
    learning_rate = "--" + next(n for n in ("learning_rate", "model_lr") if n in SCRIPTS[script].BOUNDS).replace("_", "-")
    proc = subprocess.run(
        [sys.executable, str(ROOT / script), "--seed", "-1", learning_rate, "nan"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"{script}: error:") and "--seed" in last and learning_rate in last, proc.stderr
