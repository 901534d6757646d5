import dataclasses
import errno
import importlib
import importlib.util
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro
from conftest import ROOT, check_machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import cwm_plsm as C
import datasets

TINY = ["--epochs", "2", "--batch-size", "64", "--hidden-dim", "64", "--eval-episodes", "40", "--train-episodes", "4"]


def test_ranks_ties_go_to_the_match():
    pred = torch.tensor([[0.0], [1.0], [2.0], [3.0]])
    target = torch.tensor([[0.0], [-0.5], [1.0], [1.5]])
    # row 0: own distance smallest; row 1: one closer; row 2: one closer, one tie; row 3: two closer, one tie
    for chunk in (1, 3, 4):  # a chunk of 3 compares row 3 with its own column 3 from a chunk that starts there
        np.testing.assert_array_equal(C.ranks(target, pred, chunk), [0, 1, 1, 2])


def test_ranking_metrics_chunks_and_ties():
    g = torch.Generator().manual_seed(0)
    target = torch.randn(300, 50, generator=g)
    exact = C.ranking_metrics(target, target.clone(), chunk=64)
    assert exact == {"hits_at_1": 1.0, "mrr": 1.0}
    same = C.ranking_metrics(target, torch.zeros(300, 50), chunk=7)  # every prediction ties: all hits
    assert same["hits_at_1"] == 1.0
    pred = target + 1.5 * torch.randn(300, 50, generator=g)
    a, b = C.ranking_metrics(target, pred, chunk=300), C.ranking_metrics(target, pred, chunk=13)
    assert a == b and 0 < a["hits_at_1"] < 1 and a["hits_at_1"] <= a["mrr"] <= 1
    d = ((target[:, None] - pred[None]) ** 2).sum(-1)  # c-swm's squared distances, in full
    ranks = (d < d.diagonal()[:, None]).sum(1).double()
    assert math.isclose(a["hits_at_1"], (ranks == 0).double().mean().item())
    assert math.isclose(a["mrr"], (1 / (ranks + 1)).mean().item())


def test_nan_predictions_are_misses():
    target = torch.randn(5, 3)
    pred = target.clone()
    pred[2] = float("nan")
    res = C.ranking_metrics(target, pred, chunk=2)
    assert res["hits_at_1"] == pytest.approx(0.8)


def test_loss_terms():
    g = torch.Generator().manual_seed(0)
    z, z_next, z_pred, h = (torch.randn(8, 5, generator=g) for _ in range(4))
    perm = torch.tensor([3, 2, 1, 0, 7, 6, 5, 4])
    terms = C.contrastive_loss(z, z_next, z_pred, perm, margin=1.0, hinge="prediction")
    torch.testing.assert_close(terms["contrastive_pos"], ((z_pred - z_next) ** 2).sum(-1).mean())
    torch.testing.assert_close(terms["contrastive_neg"], torch.clamp(1.0 - ((z[perm] - z_pred) ** 2).sum(-1), min=0).mean())
    state = C.contrastive_loss(z, z_next, z_pred, perm, 1.0, "state")  # c-swm's code: z_neg against z_t
    torch.testing.assert_close(state["contrastive_neg"], torch.clamp(1.0 - ((z[perm] - z) ** 2).sum(-1), min=0).mean())
    nxt = C.contrastive_loss(z, z_next, z_pred, perm, 1.0, "next")  # c-swm's paper: against z_{t+1}
    torch.testing.assert_close(nxt["contrastive_neg"], torch.clamp(1.0 - ((z[perm] - z_next) ** 2).sum(-1), min=0).mean())
    scaled = C.contrastive_loss(z, z_next, z_pred, perm, 1.0, "prediction", energy_scale=2.0 / 9)  # c-swm slots
    torch.testing.assert_close(scaled["contrastive_pos"], 2.0 / 9 * terms["contrastive_pos"])

    plsm = C.regularizers(z, h, C.Args(beta=0.1))
    assert list(plsm) == ["plsm_reg"]
    torch.testing.assert_close(plsm["plsm_reg"], 0.1 * (h**2).sum(-1).mean())  # beta * mean ||h||^2
    assert C.regularizers(z, None, C.Args(plsm=False)) == {}  # --no-plsm: no PLSM term at all
    assert C.regularizers(z, h, C.Args(bottleneck="topk")) == {}  # top-k replaces the penalty
    noquery = C.regularizers(z, None, C.Args(bottleneck="z-l2", beta=0.5))  # ablation: the penalty falls on z
    torch.testing.assert_close(noquery["plsm_reg"], 0.5 * (z**2).sum(-1).mean())
    # slots: beta sums ||h_k||^2 over the 9 slots, while c-swm's energy is 0.5 / sigma^2 = 2 times the slot mean, so
    # on equal tensors the penalty (beta = 1) is K / 2 = 4.5 times the positive term
    x = torch.randn(8, 9, 2, generator=g)
    slot_reg = C.regularizers(x, x, C.Args(arch="slots", beta=1.0))["plsm_reg"]
    torch.testing.assert_close(slot_reg, (x**2).sum((1, 2)).mean())
    slot_pos = C.contrastive_loss(x, x, 2 * x, perm, 1.0, "state", energy_scale=2.0 / 9)["contrastive_pos"]
    torch.testing.assert_close(slot_pos, 2 * (x**2).sum(-1).mean(-1).mean())
    torch.testing.assert_close(slot_reg / slot_pos, torch.tensor(4.5))
    norms = C.regularizers(z, None, C.Args(plsm=False, z_l1=0.2, z_l2=0.3))  # App. B's latent-norm baselines
    torch.testing.assert_close(norms["z_l1"], 0.2 * z.abs().sum(-1).mean())
    torch.testing.assert_close(norms["z_l2"], 0.3 * (z**2).sum(-1).mean())


def test_transition_models():
    z, a = torch.randn(6, 50), torch.randint(0, 36, (6,))
    plsm = C.Transition(50, 36, 64, plsm=True, query_dim=20)
    z_pred, h = plsm(z, a)
    assert z_pred.shape == (6, 50) and h.shape == (6, 20)
    assert plsm.query[0].in_features == 50 + 36 and plsm.dynamics[0].in_features == 20 + 36  # h = f(z, a), d(h, a)
    cwm = C.Transition(50, 36, 64, plsm=False, query_dim=20)
    z_pred, h = cwm(z, a)
    assert h is None and cwm.query is None and cwm.dynamics[0].in_features == 50 + 36  # the baseline: d(z, a)
    free = C.Transition(50, 0, 64, plsm=True, query_dim=20)  # action-free: h = f(z), delta = d(h)
    z_pred, h = free(z, torch.zeros(6, dtype=torch.long))
    assert free.query[0].in_features == 50 and free.dynamics[0].in_features == 20 and z_pred.shape == (6, 50)
    noquery = C.Transition(50, 36, 64, plsm=True, query_dim=20, bottleneck="z-l2")
    assert noquery.query is None and noquery(z, a)[1] is None


def test_topk_keeps_exactly_k():
    h = torch.randn(32, 50)
    kept = C.keep_topk(h, 15)
    assert ((kept != 0).sum(-1) == 15).all()
    assert (kept.abs().min(-1).values == 0).all() and torch.equal(kept[kept != 0], h[kept != 0])
    smallest_kept = torch.where(kept != 0, h.abs(), torch.inf).min(-1).values
    largest_dropped = torch.where(kept == 0, h.abs(), -torch.inf).max(-1).values
    assert (smallest_kept >= largest_dropped).all()
    model = C.Transition(50, 4, 32, plsm=True, query_dim=50, bottleneck="topk", topk=15)
    _, h = model(torch.randn(5, 50), torch.randint(0, 4, (5,)))
    assert ((h != 0).sum(-1) == 15).all()


def test_hybrid_free_half_never_sees_h():
    torch.manual_seed(0)
    model = C.Transition(50, 6, 32, plsm=True, query_dim=50, hybrid_split=0.5)
    z, a = torch.randn(4, 50, requires_grad=True), torch.randint(0, 6, (4,))
    z_pred, h = model(z, a)
    assert z_pred.shape == (4, 50) and model.dynamics[-1].out_features == 25 and model.free_dynamics[-1].out_features == 25
    (g,) = torch.autograd.grad(z_pred[:, 25:].sum(), h, allow_unused=True, retain_graph=True)
    assert g is None or not g.any()  # z2' = z2 + d1(z1, z2, a): no path from h
    (g,) = torch.autograd.grad(z_pred[:, :25].sum(), h)
    assert g.abs().sum() > 0  # z1' = z1 + d2(h, a)
    for p in model.query.parameters():  # another query changes z1' only
        p.data.normal_()
    z_pred2, _ = model(z, a)
    torch.testing.assert_close(z_pred2[:, 25:], z_pred[:, 25:])
    assert not torch.allclose(z_pred2[:, :25], z_pred[:, :25])


def test_weight_decay_falls_on_the_dynamics_alone():
    args = C.resolve_defaults(C.Args(dynamics_weight_decay=1e-3, hidden_dim=32))
    encoder, transition = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
    opt = C.make_optimizer(encoder, transition, args)
    rest, dyn = opt.param_groups
    assert dyn["weight_decay"] == 1e-3 and rest["weight_decay"] == 0.0
    assert {id(p) for p in dyn["params"]} == {id(p) for p in transition.dynamics.parameters()}
    n = sum(1 for _ in encoder.parameters()) + sum(1 for _ in transition.parameters())
    assert len(rest["params"]) + len(dyn["params"]) == n  # every parameter is trained, once


def test_slot_gnn():
    z = torch.randn(3, 9, 2)
    a = torch.tensor([0, 13, 35])  # object 0 up, object 3 right, object 8 left
    gnn = C.SlotTransition(2, 36, 9, 32, plsm=True, copy_action=False)
    z_pred, h = gnn(z, a)
    assert z_pred.shape == (3, 9, 2) and h.shape == (3, 9, 2)
    assert gnn.query[0].in_features == 2 + 32 + 4 and gnn.dynamics[0].in_features == 2 + 4  # f(z_k, m_k, a_k), d(h_k, a_k)
    one = C.SlotTransition(2, 4, 1, 32, plsm=False, copy_action=False)  # K = 1: no edges, zero messages
    z_pred, h = one(torch.randn(5, 1, 2), torch.randint(0, 4, (5,)))
    assert z_pred.shape == (5, 1, 2) and h is None and torch.isfinite(z_pred).all()
    copy = C.SlotTransition(4, 6, 3, 32, plsm=False, copy_action=True)  # Atari: every slot gets the action
    assert copy.dynamics[0].in_features == 4 + 32 + 6 and copy(torch.randn(2, 3, 4), torch.tensor([1, 5]))[0].shape == (
        2,
        3,
        4,
    )
    enc = C.SlotEncoder((3, 50, 50), "large", 9, 2, 32)
    assert enc(torch.zeros(2, 3, 50, 50, dtype=torch.uint8)).shape == (2, 9, 2)
    for kind in ("small", "medium"):
        assert C.SlotEncoder((6, 50, 50), kind, 3, 4, 32)(torch.zeros(2, 6, 50, 50, dtype=torch.uint8)).shape == (2, 3, 4)


@pytest.mark.parametrize(
    "overrides,message",
    [
        (dict(beta=-1.0), "--beta must be a finite number in [0, inf), got -1.0"),
        (dict(batch_size=0), "--batch-size must be an integer in [1, inf), got 0"),
        (dict(epochs=-3), "--epochs must be an integer in [1, inf), got -3"),
        (dict(horizons=(1, 11)), "--horizons must be an integer in [1, 10], got 11"),
        (dict(horizons=()), "--horizons needs at least one horizon"),
        (dict(env="dsprites", eval_objects=(2,)), "--eval-objects needs --env shapes or cubes"),
        (dict(eval_objects=(3, 10)), "--eval-objects must be in [1, --num-objects=9]"),
        (dict(dsprites_path="/no/such/file.npz"), "--dsprites-path /no/such/file.npz: does not exist"),
        (dict(dsprites_path="/"), "--dsprites-path /: is a directory; give dsprites_ndarray_*.npz"),
        (dict(env="movi"), "--env movi needs --movi-dir"),
        (dict(eval_only=True), "--eval-only needs --checkpoint"),
        (dict(arch="hybrid", plsm=False), "--arch hybrid is PLSM on half of z"),
        # 0.5 of 50 entries: the message states the valid range for this --latent-dim
        (dict(arch="hybrid", hybrid_split=0.01), "--hybrid-split must be in (0.01, 0.99) with --latent-dim 50"),
        (dict(topk=51), "--topk must be in [1, --query-dim=50]"),
        (dict(z_l1=-0.1), "--z-l1 must be a finite number in [0, inf)"),
        (dict(num_slots=0), "--num-slots must be an integer in [1, inf)"),
        # issue 16: each of these ran silently
        (dict(margin=-1.0), "--margin must be a finite number in (0, inf), got -1.0"),
        (dict(learning_rate=math.inf), "--learning-rate must be a finite number in (0, inf), got inf"),
        (dict(eval_episodes=1), "--eval-episodes must be an integer in [2, inf), got 1"),
        (dict(eval_noise=(0.1, 5.0)), "--eval-noise must be a finite number in [0, 1], got 5.0"),
        (dict(small_maps=0), "--small-maps must be an integer in [1, inf), got 0"),  # was a traceback in the conv
        (dict(seed=2**32), "--seed must be an integer in [0, 4294967295]"),
        # slot k gets object k's actions only with one slot per object (it split the 12 actions 6 / 6 over 2 slots)
        (dict(arch="slots", num_objects=3, num_slots=2), "so it needs one slot per object (3 in shapes), got --num-slots 2"),
        (dict(arch="slots", env="pong", copy_action=False), "the actions of pong name no object; pass --copy-action True"),
        (dict(resume=True, run_dir="/no/such/run"), "--resume needs --run-dir holding a checkpoint.pt"),
        (dict(checkpoint_freq=-1), "--checkpoint-freq must be an integer in [0, inf)"),
        # issue 29: a path flag that would be ignored, and flags that exclude each other
        (dict(checkpoint="model.pt"), "--checkpoint is read only with --eval-only; to continue a run: --resume"),
        (dict(eval_only=True, checkpoint="model.pt", resume=True, run_dir="."), "--eval-only and --resume exclude"),
    ],
)
def test_bad_input_gives_one_clear_line(overrides, message):
    with pytest.raises(SystemExit) as err:
        C.check_args(C.resolve_defaults(C.Args(**overrides)))  # as the script: after the per-arch defaults
    text = str(err.value)
    assert text.startswith("cwm_plsm.py: error: ") and message in text and "\n" not in text


@pytest.mark.parametrize(
    "argv,hint",
    [(["--env", "shape"], "; did you mean shapes?"), (["--env=Space_Invaders"], "; did you mean spaceinvaders?"),
     (["--seed", "2", "--env", "dsprite"], "; did you mean dsprites?"), (["--env", "atlantis"], "")],
)  # fmt: skip
def test_unknown_env_suggests_the_closest_dataset(argv, hint):
    """tyro refused an unknown --env with a box of usage text; now one line with the closest names (difflib, ignoring
    case, "_" and "-"), and where to find every choice."""
    env = argv[-1].split("=")[-1]
    with pytest.raises(SystemExit) as err:
        C.check_env_flag(argv)
    assert str(err.value) == (
        f"cwm_plsm.py: error: --env {env} is not a dataset of cwm_plsm.py{hint} (every choice: "
        "python cwm_plsm.py --help, docs/cwm_plsm.md#usage)"
    )
    C.check_env_flag(["--env", "shapes", "--env=wall"])  # valid names pass
    docs = (ROOT / "docs" / "cwm_plsm.md").read_text()
    assert all(f"`{e}`" in docs.split("## Usage")[1].split("## Logged metrics")[0] for e in C.ENVS)  # the docs list them


def test_bad_env_is_rejected_in_one_line(run_script):
    proc = run_script("cwm_plsm.py", "--env", "shape", check=False, timeout=60)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and "\u2502" not in proc.stderr  # no usage box
    assert proc.stderr.strip() == proc.stderr.strip().splitlines()[-1] and "did you mean shapes?" in proc.stderr


def test_track_without_wandb_fails_before_the_run_dir(monkeypatch, tmp_path):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit) as err:
        C.check_args(C.resolve_defaults(C.Args(track=True, run_dir=str(tmp_path / "run"))))
    assert str(err.value) == (
        "cwm_plsm.py: error: --track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"
    )
    assert not (tmp_path / "run").exists()


def test_slots_with_one_slot_per_object_or_copied_actions_pass():
    cases = [(dict(num_objects=3), 12, 4), (dict(num_objects=3, num_slots=2, copy_action=True), 12, 12),
             (dict(env="pong"), 6, 6), (dict(env="dsprites"), 32, 8), (dict(env="bouncing"), 0, 0)]  # fmt: skip
    for overrides, num_actions, slot_actions in cases:  # (flags, the data's actions, the actions each slot sees)
        args = C.resolve_defaults(C.Args(arch="slots", **overrides))
        C.check_args(args)  # no SystemExit
        encoder, transition = C.build_model(args, (3, 50, 50), num_actions, torch.device("cpu"))
        assert transition.slot_actions == slot_actions, overrides


def test_copy_action_from_the_command_line(run_script):
    """The form the docs and the error message give, --copy-action True / False, parses; the bare flag did not."""
    assert tyro.cli(C.Args, args=["--copy-action", "True"]).copy_action is True
    assert tyro.cli(C.Args, args=["--copy-action", "False"]).copy_action is False
    assert tyro.cli(C.Args, args=[]).copy_action is None
    # parsed, then refused by check_args: the slot-count line, not a usage error
    proc = run_script(
        "cwm_plsm.py",
        "--arch",
        "slots",
        "--num-objects",
        "3",
        "--num-slots",
        "2",
        "--copy-action",
        "False",
        check=False,
        timeout=60,
    )
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    assert last.startswith("cwm_plsm.py: error: --copy-action False") and "pass --copy-action True" in last


def read_scalars(run_dir):
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def check_summary(run_dir, env, plsm, horizons=("1", "5", "10")):
    """Assert the CONVENTIONS keys and value ranges of a run's summary.json, and return it."""
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("script", "env", "seed", "plsm", "beta", "global_step", "wall_time_s", "sps", "args", "model", "eval"):
        assert key in summary
    assert summary["script"] == "cwm_plsm.py" and summary["env"] == env and summary["plsm"] is plsm
    assert summary["model"] == C.model_name(
        C.Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in summary["args"].items()})
    )
    assert sorted(summary["eval"]) == sorted(horizons)
    for res in summary["eval"].values():
        assert 0 <= res["hits_at_1"] <= res["mrr"] <= 1
    assert (run_dir / "hits_at_1.png").stat().st_size > 0
    check_machine(summary)
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("env", ["shapes", "cubes", "pong", "spaceinvaders", "dsprites", "bouncing"])
def test_smoke_every_dataset(env, run_script, tmp_path):
    run_script("cwm_plsm.py", "--env", env, *TINY, "--run-dir", str(tmp_path))
    summary = check_summary(tmp_path, env, plsm=True)
    length = {"pong": 10, "spaceinvaders": 10, "bouncing": 20}.get(env, 100)
    assert summary["global_step"] == 2 * 4 * length  # epochs x transitions
    scalars = read_scalars(tmp_path)
    for tag in (
        "losses/total",
        "losses/contrastive_pos",
        "losses/contrastive_neg",
        "losses/plsm_reg",
        "stats/z_norm",
        "stats/h_norm",
        "charts/SPS",
        "eval/hits_at_1_h10",
        "eval/mrr_h1",
    ):
        assert tag in scalars and all(math.isfinite(v) for v in scalars[tag]), tag


@pytest.mark.slow
def test_baseline_has_no_plsm_term(run_script, tmp_path):
    run_script("cwm_plsm.py", "--env", "shapes", "--no-plsm", *TINY, "--run-dir", str(tmp_path))
    check_summary(tmp_path, "shapes", plsm=False)
    scalars = read_scalars(tmp_path)
    assert "losses/plsm_reg" not in scalars and "stats/h_norm" not in scalars and "losses/contrastive_pos" in scalars


@pytest.mark.slow
def test_movi_from_exported_frames(run_script, tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    for split, n in (("train", 3), ("validation", 5)):
        for v in range(n):
            d = tmp_path / "movi" / split / f"{v:04d}"
            d.mkdir(parents=True)
            for i in range(24):
                Image.fromarray(rng.integers(0, 255, (24, 24, 3), dtype=np.uint8)).save(d / f"{i:02d}.png")
    run_script(
        "cwm_plsm.py", "--env", "movi", "--movi-dir", str(tmp_path / "movi"), *TINY[:6], "--run-dir", str(tmp_path / "run")
    )
    summary = check_summary(tmp_path / "run", "movi", plsm=True)
    assert summary["global_step"] == 2 * 3 * 20


VARIANTS = {
    "cswm": ["--arch", "slots", "--no-plsm"],
    "cswm-plsm": ["--arch", "slots"],
    "hybrid": ["--arch", "hybrid"],
    "plsm-topk": ["--bottleneck", "topk"],
    "plsm-noquery": ["--bottleneck", "z-l2"],
    "plsm-wd": ["--dynamics-weight-decay", "1e-3"],
    "cwm-l1": ["--no-plsm", "--z-l1", "0.01"],
    "cwm-l2": ["--no-plsm", "--z-l2", "0.01"],
}


@pytest.mark.slow
@pytest.mark.parametrize("model", sorted(VARIANTS))
def test_smoke_every_variant(model, run_script, tmp_path):
    run_script("cwm_plsm.py", "--env", "shapes", *TINY, *VARIANTS[model], "--run-dir", str(tmp_path))
    summary = check_summary(tmp_path, "shapes", plsm="--no-plsm" not in VARIANTS[model])
    assert summary["model"] == model
    scalars = read_scalars(tmp_path)
    expected = {
        "plsm_reg": model in ("cswm-plsm", "hybrid", "plsm-noquery", "plsm-wd"),
        "z_l1": model == "cwm-l1",
        "z_l2": model == "cwm-l2",
    }
    for term, present in expected.items():
        assert (f"losses/{term}" in scalars) == present, term
    assert all(math.isfinite(v) for v in scalars["losses/total"])


@pytest.mark.slow
def test_slots_on_atari_with_one_object_grid(run_script, tmp_path):
    run_script("cwm_plsm.py", "--env", "pong", "--arch", "slots", *TINY, "--run-dir", str(tmp_path / "pong"))
    s = check_summary(tmp_path / "pong", "pong", plsm=True)
    assert s["args"]["copy_action"] is True and s["args"]["extractor"] == "medium" and s["args"]["slot_dim"] == 4
    run_script(
        "cwm_plsm.py", "--env", "shapes", "--num-objects", "1", "--arch", "slots", *TINY, "--run-dir", str(tmp_path / "k1")
    )
    assert check_summary(tmp_path / "k1", "shapes", plsm=True)["args"]["num_slots"] == 1


@pytest.mark.slow
def test_save_eval_only_and_determinism(run_script, tmp_path):
    flags = ["--env", "shapes", *TINY, "--encoder", "small", "--hinge", "state"]
    run_script("cwm_plsm.py", *flags, "--save-model", "--run-dir", str(tmp_path / "a"))
    run_script("cwm_plsm.py", *flags, "--run-dir", str(tmp_path / "b"))
    a, b = check_summary(tmp_path / "a", "shapes", True), check_summary(tmp_path / "b", "shapes", True)
    assert a["eval"] == b["eval"]  # the same seed on CPU gives the same numbers
    run_script(
        "cwm_plsm.py",
        "--eval-only",
        "--checkpoint",
        str(tmp_path / "a" / "model.pt"),
        "--eval-episodes",
        "40",
        "--run-dir",
        str(tmp_path / "e"),
    )
    e = check_summary(tmp_path / "e", "shapes", True)
    assert e["eval"] == a["eval"] and e["args"]["encoder"] == "small"  # the shape came from the checkpoint


@pytest.mark.slow
def test_generalization_evaluations(run_script, tmp_path):
    run_script(
        "cwm_plsm.py",
        "--env",
        "shapes",
        *TINY,
        "--eval-objects",
        "1",
        "3",
        "--horizons",
        "1",
        "5",
        "--run-dir",
        str(tmp_path / "s"),
    )
    s = check_summary(tmp_path / "s", "shapes", True, horizons=("1", "5"))
    assert sorted(s["eval_objects_1"]) == ["1", "5"] and "eval_objects_3" in s
    run_script("cwm_plsm.py", "--env", "dsprites", *TINY, "--eval-noise", "0.1", "0.2", "--run-dir", str(tmp_path / "d"))
    d = check_summary(tmp_path / "d", "dsprites", True)
    for key in ("eval_noise_0.1", "eval_noise_0.2"):
        assert all(0 <= d[key][h]["hits_at_1"] <= 1 for h in ("1", "5", "10"))
    assert d["eval_noise_0.2"] != d["eval"]


@pytest.mark.slow
def test_short_training_learns_shapes(run_script, tmp_path):
    """A learning check: 40 episodes, 4 epochs of PLSM with the small extractor beat chance (1/200) by far."""
    run_script(
        "cwm_plsm.py",
        "--env",
        "shapes",
        "--encoder",
        "small",
        "--train-episodes",
        "40",
        "--epochs",
        "4",
        "--batch-size",
        "128",
        "--eval-episodes",
        "200",
        "--run-dir",
        str(tmp_path),
    )
    s = check_summary(tmp_path, "shapes", True)
    assert s["eval"]["1"]["hits_at_1"] > 0.5, s["eval"]


RESUME_FLAGS = [
    "--env",
    "shapes",
    "--encoder",
    "small",
    "--train-episodes",
    "4",
    "--eval-episodes",
    "40",
    "--batch-size",
    "64",
    "--hidden-dim",
    "64",
    "--epochs",
    "20",
]


@pytest.fixture(scope="module")
def whole_run(run_script, tmp_path_factory):
    """The uninterrupted tiny run that the interrupted and resumed runs must match: its run dir."""
    run_dir = tmp_path_factory.mktemp("whole")
    run_script("cwm_plsm.py", *RESUME_FLAGS, "--run-dir", str(run_dir))
    return run_dir


def interrupted(data_dir, run_dir, sig, flags=RESUME_FLAGS):
    """Start a tiny run, send ``sig`` once its first checkpoint.pt exists, and return (exit status, stderr)."""
    env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir)}  # as run_script: the same thread count
    cmd = [sys.executable, str(ROOT / "cwm_plsm.py"), *flags, "--run-dir", str(run_dir)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    return proc.returncode, stderr


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_same_numbers(data_dir, run_script, whole_run, tmp_path):
    """A run killed outright (no handler runs) resumes from the checkpoint.pt that the default --checkpoint-freq 1 wrote."""
    cut = tmp_path / "cut"
    status, _ = interrupted(data_dir, cut, signal.SIGKILL)
    assert status == -signal.SIGKILL and not (cut / "summary.json").exists()  # killed mid-run
    run_script("cwm_plsm.py", *RESUME_FLAGS, "--resume", "--run-dir", str(cut))
    whole, resumed = (json.loads((d / "summary.json").read_text()) for d in (whole_run, cut))
    assert resumed["eval"] == whole["eval"] and resumed["global_step"] == whole["global_step"]
    changed = run_script(
        "cwm_plsm.py", *RESUME_FLAGS, "--learning-rate", "0.01", "--resume", "--run-dir", str(cut), check=False
    )
    assert changed.returncode != 0 and "--learning-rate 0.001 -> 0.01" in changed.stderr


@pytest.mark.slow
def test_sigint_names_the_command_that_resumes_to_the_same_numbers(data_dir, run_script, whole_run, tmp_path):
    """Ctrl-C: exit status 130 and one line naming the checkpoint and the command; no traceback, no temporary file.
    The printed command then completes the run to the uninterrupted run's numbers and losses."""
    cut = tmp_path / "cut"
    status, stderr = interrupted(data_dir, cut, signal.SIGINT)
    line = stderr.strip().splitlines()[-1]
    assert status == 130 and "Traceback" not in stderr and not (cut / "summary.json").exists(), stderr
    prefix = f"cwm_plsm.py: interrupted by SIGINT; resume from {cut / 'checkpoint.pt'} with: "
    assert line.startswith(prefix) and not list(cut.glob(".*.tmp")), line
    command = shlex.split(line[len(prefix) :])
    assert command[:2] == ["python", str(ROOT / "cwm_plsm.py")] and command[-3:] == ["--run-dir", str(cut), "--resume"]
    run_script("cwm_plsm.py", *command[2:])
    whole, resumed = (json.loads((d / "summary.json").read_text()) for d in (whole_run, cut))
    assert resumed["eval"] == whole["eval"] and resumed["global_step"] == whole["global_step"]
    losses = [{k: v for k, v in read_scalars(d).items() if k.startswith("losses/")} for d in (whole_run, cut)]
    assert losses[0] == losses[1] and losses[0]["losses/total"]


@pytest.mark.slow
def test_sigterm_stops_with_the_same_line(data_dir, tmp_path):
    status, stderr = interrupted(data_dir, tmp_path / "cut", signal.SIGTERM)
    line = stderr.strip().splitlines()[-1]
    assert status == 143 and "Traceback" not in stderr and not list((tmp_path / "cut").glob(".*.tmp")), stderr
    assert line.startswith(f"cwm_plsm.py: interrupted by SIGTERM; resume from {tmp_path / 'cut' / 'checkpoint.pt'} with: ")


def test_resume_may_change_only_what_does_not_shape_the_run():
    """--resume accepts the same arguments as before the redesign (what evaluates, logs or runs the epochs to come) and
    refuses every other change in one line; --eval-only takes from its file exactly the model's shape."""
    shaping = {
        "env",
        "num_objects",
        "encoder",
        "small_maps",
        "hidden_dim",
        "latent_dim",
        "plsm",
        "query_dim",
        "arch",
        "bottleneck",
        "topk",
        "hybrid_split",
        "extractor",
        "num_slots",
        "slot_dim",
        "copy_action",
    }
    training = {
        "seed",
        "data_seed",
        "train_episodes",
        "batch_size",
        "learning_rate",
        "bf16",
        "margin",
        "hinge",
        "keep",
        "beta",
        "dynamics_weight_decay",
        "z_l1",
        "z_l2",
        "dsprites_path",
        "movi_dir",
    }
    fields = set(dataclasses.asdict(C.Args()))
    assert set(C.RESUME_MAY_CHANGE) == fields - shaping - training and set(C.EVAL_FROM_CLI) == fields - shaping
    saved = dataclasses.asdict(C.resolve_defaults(C.Args()))
    C.check_resume(saved, C.resolve_defaults(C.Args(epochs=200, eval_episodes=50, horizons=(1,), log_freq=5)))
    for change in (dict(hidden_dim=64), dict(seed=2), dict(beta=0.5), dict(keep="best")):
        with pytest.raises(SystemExit) as err:
            C.check_resume(saved, C.resolve_defaults(C.Args(**change)))
        name, value = next(iter(change.items()))
        text = str(err.value)
        assert text.startswith("cwm_plsm.py: error: --resume with arguments that differ from the checkpoint's: ")
        assert f"--{name.replace('_', '-')} {saved[name]} -> {value}" in text and "\n" not in text


def test_interrupt_before_the_first_checkpoint(tmp_path, capsys):
    """In-process: the handler's line when no checkpoint.pt exists yet, and its exit status."""
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        C.stop_on_signals(tmp_path, False)
        with pytest.raises(SystemExit) as err:
            signal.raise_signal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert err.value.code == 130
    assert capsys.readouterr().err == (
        "cwm_plsm.py: interrupted by SIGINT; no checkpoint.pt was written yet (see "
        "--checkpoint-freq), so it cannot be resumed\n"
    )


def test_writes_are_atomic_and_fail_in_one_line(tmp_path):
    """checkpoint.pt, model.pt, summary.json, hits_at_1.png: an interrupted write leaves the previous file and no
    temporary file; a failed one (a full disk) ends in one line naming the run dir and the file."""
    path = tmp_path / "checkpoint.pt"
    C.save_checkpoint(path, {"epoch": 1})
    assert torch.load(path, weights_only=True) == {"script": "cwm_plsm.py", "epoch": 1}

    def interrupted_write(tmp):
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    def full_disk(tmp):
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(KeyboardInterrupt):
        C.atomic_write(path, interrupted_write)
    with pytest.raises(SystemExit) as err:
        C.atomic_write(tmp_path / "model.pt", full_disk)
    assert str(err.value) == f"cwm_plsm.py: error: --run-dir {tmp_path}: cannot write model.pt (No space left on device)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    assert torch.load(path, weights_only=True)["epoch"] == 1


@pytest.mark.slow
def test_nonfinite_loss_stops_or_is_skipped(run_script, tmp_path):
    flags = ["--env", "shapes", *TINY, "--learning-rate", "1e30", "--log-freq", "1"]  # diverges within two steps
    proc = run_script("cwm_plsm.py", *flags, "--run-dir", str(tmp_path / "stop"), check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert lines[-1].startswith("cwm_plsm.py: error: non-finite loss term ") and "(global_step=" in lines[-1]
    assert lines[-1].endswith("; no checkpoint was written"), lines[-1]  # it diverges in epoch 1, before a checkpoint
    assert not (tmp_path / "stop" / "summary.json").exists()
    # the weights blow up in the first step and every later batch is skipped: a whole epoch skipped stops the run
    proc = run_script("cwm_plsm.py", *flags, "--skip-nonfinite", "--run-dir", str(tmp_path / "skip"), check=False)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and not (tmp_path / "skip" / "summary.json").exists()
    assert last.startswith("cwm_plsm.py: error: --skip-nonfinite skipped every batch of epoch 2"), last
    # epoch 1 trains its first batch (13 skipped on the CPUs seen so far; one more finite step would make it 12) before
    # the loss overflows, then every batch is skipped, each logged: the log must hold every count the error line gives
    # (it once lost the last, which the writer had not flushed before the exit)
    counts = read_scalars(tmp_path / "skip")["charts/skipped_batches"]
    assert counts == list(range(1, len(counts) + 1)) and len(counts) in (12, 13), counts
    assert f"{len(counts)} skipped in all" in last


def test_nonfinite_parameters_stop_the_run(monkeypatch):
    """A parameter that turned NaN while the loss was still finite (or skipped) is named, once per epoch."""
    args = C.resolve_defaults(C.Args(hidden_dim=16))
    encoder, transition = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
    assert C.first_nonfinite({"encoder": encoder, "transition": transition}) is None
    with torch.no_grad():
        transition.dynamics[0].bias[3] = math.inf
    assert C.first_nonfinite({"encoder": encoder, "transition": transition}) == "transition.dynamics.0.bias"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["garbage", "legacy-magic", "not-a-model", "empty-args"])
def test_bad_checkpoint_and_run_dir(kind, run_script, tmp_path):
    bad = tmp_path / "model.pt"
    if kind in ("garbage", "legacy-magic"):  # b"junk ..." reaches torch's legacy reader, which raised a KeyError
        bad.write_bytes(b"not a checkpoint" if kind == "garbage" else b"junk junk junk")
    elif kind == "not-a-model":
        torch.save({"weights": torch.zeros(3)}, bad)
    else:  # every key, but no recorded arguments: was a KeyError on ckpt["args"]["env"]
        torch.save({"args": {}, "encoder": {}, "transition": {}, "obs_shape": [3, 50, 50], "num_actions": 36}, bad)
    proc = run_script(
        "cwm_plsm.py", "--eval-only", "--checkpoint", str(bad), "--run-dir", str(tmp_path / "e"), check=False, timeout=60
    )
    last = proc.stderr.strip().splitlines()[-1]
    assert (
        proc.returncode != 0
        and "Traceback" not in proc.stderr
        and last.startswith(f"cwm_plsm.py: error: --checkpoint {bad}: ")
    )
    assert not (tmp_path / "e").exists()  # nothing left behind
    (tmp_path / "file").write_text("")
    proc = run_script("cwm_plsm.py", "--run-dir", str(tmp_path / "file" / "run"), check=False, timeout=60)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().endswith(
        f"--run-dir {tmp_path / 'file' / 'run'}: {tmp_path / 'file'} is a file, not a directory"
    )


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(train_episodes=10**9), r"lower --train-episodes \(now 1000000000; at most \d+ fit\)$"),
        (dict(eval_episodes=10**9), r"lower --eval-episodes \(now 1000000000; at most \d+ fit\)$"),
        (dict(hidden_dim=10**9), r"lower --hidden-dim \(now 1000000000\) or --latent-dim$"),
    ],
)
def test_too_large_for_memory_stops_before_building(overrides, message, capsys):
    """The memory estimate (parameters, gradients and Adam; the datasets) stops a run that cannot fit, in one line
    naming the flag to lower, before any data or weights exist (it was numpy's or torch's allocation error, or a
    machine swapping). It builds the model on the meta device and draws from no RNG."""
    args = C.resolve_defaults(C.Args(**overrides))
    rng = torch.get_rng_state()
    with pytest.raises(SystemExit) as err:
        C.check_memory(args, torch.device("cpu"))
    text = str(err.value)
    assert text.startswith("cwm_plsm.py: error: the run needs about ") and re.search(message, text) and "\n" not in text, text
    C.check_memory(C.resolve_defaults(C.Args()), torch.device("cpu"))  # the paper's setting fits, and says so
    line = capsys.readouterr().out.strip()
    # 1000 x 101 and 10,000 x 11 frames of 50 x 50 x 3 bytes; 6.29M parameters of 4 x 4 bytes
    assert re.fullmatch(
        r"memory: 6\.29M parameters, 0\.09 GiB with gradients and Adam; datasets 1\.47 GiB in memory "
        r"\(train 0\.71, eval 0\.77\); this machine has [\d.]+ GiB",
        line,
    ), line
    assert torch.equal(torch.get_rng_state(), rng)


def test_too_large_for_memory_from_the_shell(run_script, tmp_path):
    flags = ["--env", "shapes", *TINY, "--train-episodes", "1000000000", "--run-dir", str(tmp_path / "r")]  # the last wins
    proc = run_script("cwm_plsm.py", *flags, check=False, timeout=120)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and "lower --train-episodes" in last
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
@pytest.mark.parametrize("env", ["shapes", "cubes", "pong", "spaceinvaders", "dsprites", "bouncing", "movi", "heart", "wall"])
def test_memory_estimate_knows_the_data_shapes(env, data_dir, tmp_path):
    """DATA_SHAPES (what the estimate assumes before any data exists) against the data datasets.py generates."""
    kw = dict(num_episodes=2, episode_length=3, data_dir=data_dir)
    if env == "movi":
        from PIL import Image

        for v in range(2):
            (tmp_path / "train" / f"{v}").mkdir(parents=True)
            for i in range(7):
                Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "train" / f"{v}" / f"{i}.png")
        data = datasets.movi(tmp_path, "train", episode_length=3, data_dir=tmp_path / "cache")
    elif env in ("pong", "spaceinvaders"):
        data = datasets.atari(env, num_episodes=3, episode_length=10, data_dir=data_dir)  # test_datasets.py's: cached
    elif env in ("shapes", "cubes"):
        data = getattr(datasets, env)(num_objects=3, **kw)
    else:
        data = getattr(datasets, env)(**kw)
    frame, stack, actions = C.DATA_SHAPES[env]
    assert (data.frames.shape[2:], data.stack, data.num_actions) == (frame, stack, 12 if actions is None else actions)
    args = C.Args(env=env, num_objects=3, train_episodes=5, eval_episodes=7, movi_dir=str(tmp_path))
    if env == "movi":
        (tmp_path / "validation" / "0").mkdir(parents=True)
    obs_shape, num_actions, (train_n, train_each), (eval_n, eval_each) = C.data_shape(args)
    assert obs_shape == data.obs_shape and num_actions == data.num_actions
    length = C.DATA_DEFAULTS[env][1]
    assert train_each == (length + stack) * data.frames[0, 0].nbytes and eval_each == (10 + stack) * data.frames[0, 0].nbytes
    assert (train_n, eval_n) == ((2, 1) if env == "movi" else (5, 7))  # movi: one episode per video folder, at most


@pytest.mark.slow
def test_progress_lines_in_training_and_evaluation(run_script, tmp_path):
    proc = run_script(
        "cwm_plsm.py", "--env", "shapes", *TINY, "--progress-interval", "0", "--eval-chunk", "16", "--run-dir", str(tmp_path)
    )
    lines = proc.stdout.splitlines()
    training = [line for line in lines if line.startswith("epoch ")]
    assert len(training) == 2 * 7  # every batch of 400 transitions in 64s, 2 epochs: each with the training's ETA
    assert all(re.search(r" ETA \d+:\d\d:\d\d for training, run ETA \d+:\d\d:\d\d$", line) for line in training), training
    assert training[-1].startswith("epoch 2/2 global_step=800 ") and "contrastive_pos=" in training[-1]
    for part in (
        "eval: rolled out 16/40 episodes, ETA ",
        "eval: rolled out 32/40 episodes, ETA ",
        "eval horizon 10: ranked 32/40 rows, ETA ",
    ):
        line = next(line for line in lines if line.startswith(part))
        assert re.search(r"ETA \d+:\d\d:\d\d for them, run ETA \d+:\d\d:\d\d$", line), line
    # the first line of every phase carries the whole run's ETA: data ("?": nothing measured yet), training, evaluation
    assert next(line for line in lines if line.startswith("loading the training and eval sets")).endswith(", run ETA ?")
    assert re.search(
        r"^evaluating on 40 eval episodes, horizons \[1, 5, 10\], run ETA \d+:\d\d:\d\d$",
        next(line for line in lines if line.startswith("evaluating on")),
    ), lines
    assert "nan" not in proc.stdout.lower()


def test_training_defaults_follow_the_arch_and_a_passed_value_wins():
    flat, slots = C.resolve_defaults(C.Args()), C.resolve_defaults(C.Args(arch="slots"))
    picked = ("learning_rate", "batch_size", "hinge", "keep")
    assert [getattr(flat, k) for k in picked] == [1e-3, 512, "prediction", "final"]  # the paper's Table 2
    assert [getattr(slots, k) for k in picked] == [5e-4, 1024, "state", "best"]  # c-swm's train.py, with or without PLSM
    assert C.resolve_defaults(C.Args(arch="slots", plsm=False)).learning_rate == 5e-4
    assert C.resolve_defaults(C.Args(arch="hybrid")).batch_size == 512
    passed = C.resolve_defaults(C.Args(arch="slots", learning_rate=1e-3, batch_size=512, hinge="prediction", keep="final"))
    assert [getattr(passed, k) for k in picked] == [1e-3, 512, "prediction", "final"]
    cli = C.resolve_defaults(tyro.cli(C.Args, args=["--arch", "slots", "--batch-size", "256"]))
    assert (cli.batch_size, cli.learning_rate) == (256, 5e-4)


def test_slot_convolutions_get_cswm_init():
    torch.manual_seed(0)
    encoder, _ = C.build_model(C.resolve_defaults(C.Args(arch="slots", hidden_dim=32)), (3, 50, 50), 36, torch.device("cpu"))
    convs = [m for m in encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 2
    for conv in convs:  # Xavier-uniform: U(-b, b), b = sqrt(6 / (fan_in + fan_out)); zero biases
        fan_in, fan_out = conv.weight[0].numel(), conv.weight.shape[0] * conv.weight[0, 0].numel()
        bound = math.sqrt(6 / (fan_in + fan_out))
        assert (conv.bias == 0).all() and 0.9 * bound < conv.weight.abs().max() <= bound
    flat, _ = C.build_model(C.resolve_defaults(C.Args(hidden_dim=32)), (3, 50, 50), 36, torch.device("cpu"))
    assert flat.cnn[0].bias.abs().sum() > 0  # the flat model keeps PyTorch's default init


def test_ranking_is_exact_where_float32_cdist_ties():
    # squared distances 1 + 2^-23 (own) and 1 (another prediction): distinct in float32, but both square roots round
    # to 1.0, so a ranking by float32 cdist counts sample 0 as a hit
    target = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    pred = torch.tensor([[1.0, 3 * 2.0**-13], [1.0, 0.0]])
    sq = ((target[:, None] - pred[None]) ** 2).sum(-1)
    assert sq[0, 0] == 1 + 2.0**-23 and sq[0, 1] == 1.0
    dist = torch.cdist(target, pred, compute_mode="donot_use_mm_for_euclid_dist")
    assert dist[0, 0] == dist[0, 1] and dist[1, 1] < dist[1, 0]  # a tie in row 0: its rank would be 0
    np.testing.assert_array_equal(C.ranks(target, pred, chunk=2), [1, 0])
    for chunk in (1, 2):
        assert C.ranking_metrics(target, pred, chunk) == {"hits_at_1": 0.5, "mrr": 0.75}  # sample 0 has rank 1
    # the same pair among 200 random samples, in a chunk that does not start at row 0: every rank equals the rank by
    # squared distances computed in full
    g = torch.Generator().manual_seed(0)
    target, pred = torch.randn(200, 2, generator=g) + 10, torch.randn(200, 2, generator=g) + 10
    target[150], pred[150], pred[151] = torch.tensor([0.0, 0.0]), torch.tensor([1.0, 3 * 2.0**-13]), torch.tensor([1.0, 0.0])
    sq = ((target[:, None] - pred[None]) ** 2).sum(-1)
    ranks = (sq < sq.diagonal()[:, None]).sum(1).double()
    assert ranks[150] == 1
    expected = {"hits_at_1": (ranks == 0).double().mean().item(), "mrr": (1 / (ranks + 1)).mean().item()}
    assert C.ranking_metrics(target, pred, chunk=64) == expected


def test_chunked_eval_equals_one_pass_over_all_episodes():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    data = datasets.Episodes(rng.integers(0, 256, (30, 11, 3, 50, 50), dtype=np.uint8), rng.integers(0, 36, (30, 10)), 36, 1)
    for arch in ("slots", "flat"):
        args = C.resolve_defaults(C.Args(arch=arch, encoder="small", hidden_dim=32))
        encoder, transition = C.build_model(args, data.obs_shape, 36, torch.device("cpu"))
        for p in transition.parameters():  # large updates, so that the predictions are not all hits
            p.data.mul_(30.0)
        chunked = C.evaluate(encoder, transition, data, (1, 5, 10), torch.device("cpu"), chunk=7)
        whole = C.evaluate(encoder, transition, data, (10, 1, 5), torch.device("cpu"), chunk=30)
        assert chunked == whole and list(chunked) == ["1", "5", "10"]
        with torch.no_grad():  # the unchunked protocol, with c-swm's full matrix of squared distances
            encoder.eval(), transition.eval()
            pred = encoder(torch.from_numpy(data.observations(0)))
            for t in range(5):
                pred = transition(pred, torch.from_numpy(data.actions[:, t]))[0]
            target = encoder(torch.from_numpy(data.observations(5))).flatten(1)
        sq = ((target[:, None] - pred.flatten(1)[None]) ** 2).sum(-1)
        ranks = (sq < sq.diagonal()[:, None]).sum(1).double()
        assert 0 < (ranks == 0).double().mean().item() < 1, arch
        assert chunked["5"] == {"hits_at_1": (ranks == 0).double().mean().item(), "mrr": (1 / (ranks + 1)).mean().item()}


def test_step_runs_the_encoder_on_obs_and_next_obs_separately():
    torch.manual_seed(0)
    args = C.resolve_defaults(C.Args(arch="slots", plsm=False, hidden_dim=32, num_slots=5))
    encoder, transition = C.build_model(args, (3, 50, 50), 20, torch.device("cpu"))
    obs, next_obs = (torch.randint(0, 256, (8, 3, 50, 50), dtype=torch.uint8) for _ in range(2))
    actions, neg_idx = torch.randint(0, 20, (8,)), torch.tensor([3, 7, 5, 6, 2, 1, 0, 4])
    conv, bn = encoder.cnn[0], encoder.cnn[1]
    with torch.no_grad():  # each pass's batch statistics, per channel, over N x H x W
        x, x_next = conv(obs.float() / 255), conv(next_obs.float() / 255)
    terms, z, h = C.step_losses(encoder, transition, obs, next_obs, actions, neg_idx, args, 2.0 / 5)
    assert bn.num_batches_tracked == 2 and h is None
    mean, mean_next = x.mean((0, 2, 3)), x_next.mean((0, 2, 3))
    var, var_next = x.var((0, 2, 3)), x_next.var((0, 2, 3))  # the running variance takes the unbiased one
    torch.testing.assert_close(bn.running_mean, 0.9 * 0.1 * mean + 0.1 * mean_next)
    torch.testing.assert_close(bn.running_var, 0.9 * (0.9 + 0.1 * var) + 0.1 * var_next)
    other = torch.randint(0, 256, (8, 3, 50, 50), dtype=torch.uint8)  # z_t normalises with obs's statistics alone
    _, z_other, _ = C.step_losses(encoder, transition, obs, other, actions, neg_idx, args, 2.0 / 5)
    torch.testing.assert_close(z_other, z)
    z_next = encoder(next_obs)
    z_pred = transition(z, actions)[0]
    torch.testing.assert_close(terms["contrastive_pos"], 0.4 * ((z_pred - z_next) ** 2).sum((1, 2)).mean())
    torch.testing.assert_close(terms["contrastive_neg"], torch.relu(1 - 0.4 * ((z[neg_idx] - z) ** 2).sum((1, 2))).mean())


def test_keep_best_keeps_the_lowest_loss_model():
    encoder, transition = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    best = None
    for epoch, loss in enumerate([3.0, 1.0, 2.0, 1.0, math.nan], start=1):
        torch.nn.init.constant_(encoder.weight, epoch)
        best = C.keep_best(best, epoch, loss, encoder, transition)
    # the strict improvement of c-swm's train.py: epoch 4 ties epoch 2 and is not kept; a NaN epoch never is
    assert best["epoch"] == 2 and best["loss"] == 1.0 and (best["encoder"]["weight"] == 2).all()
    assert C.keep_best(None, 1, math.nan, encoder, transition) is None


@pytest.mark.slow
def test_slots_keep_the_lowest_loss_model_through_resume_and_save(run_script, tmp_path):
    flags = ["--env", "shapes", "--arch", "slots", *TINY[2:], "--checkpoint-freq", "1", "--save-model"]
    run_script("cwm_plsm.py", *flags, "--epochs", "2", "--run-dir", str(tmp_path))
    s = check_summary(tmp_path, "shapes", plsm=True)
    losses = read_scalars(tmp_path)["charts/epoch_loss"]
    assert len(losses) == 2 and s["kept_epoch"] == 1 + int(np.argmin(losses))  # the first epoch of lowest loss
    assert torch.load(tmp_path / "model.pt", weights_only=True)["kept_epoch"] == s["kept_epoch"]
    # checkpoint.pt (after epoch 1) carries the kept model; make it unbeatable, and the resumed run must keep it
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["epoch"] == 1 and ckpt["best"]["epoch"] == 1
    ckpt["best"]["loss"] = -1.0
    torch.save(ckpt, tmp_path / "checkpoint.pt")
    run_script("cwm_plsm.py", *flags, "--epochs", "3", "--resume", "--run-dir", str(tmp_path))
    resumed = check_summary(tmp_path, "shapes", plsm=True)
    assert resumed["kept_epoch"] == 1 and resumed["global_step"] == 3 * 400
    assert len(read_scalars(tmp_path)["charts/epoch_loss"]) == 3
    saved = torch.load(tmp_path / "model.pt", weights_only=True)
    for part in ("encoder", "transition"):
        assert all(torch.equal(saved[part][k], v) for k, v in ckpt["best"][part].items()), part
    run_script(
        "cwm_plsm.py",
        "--eval-only",
        "--checkpoint",
        str(tmp_path / "model.pt"),
        "--eval-episodes",
        "40",
        "--run-dir",
        str(tmp_path / "e"),
    )
    e = check_summary(tmp_path / "e", "shapes", plsm=True)
    assert e["eval"] == resumed["eval"] and e["kept_epoch"] == 1  # the kept model was evaluated


@pytest.mark.parametrize("arch", ["flat", "slots"])
def test_bf16_keeps_the_loss_and_fp32_state(arch):
    """--bf16 autocasts the encoder's and transition's matmuls only: on a fixed batch the total loss moves by < 1%,
    every loss term and latent comes back fp32, and the weights, gradients, BatchNorm statistics and Adam's state
    stay fp32 after a step."""
    obs, next_obs = (torch.randint(0, 256, (32, 3, 50, 50), dtype=torch.uint8) for _ in range(2))
    actions, neg_idx = torch.randint(0, 20, (32,)), torch.randperm(32, generator=torch.Generator().manual_seed(1))
    losses = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        args = C.resolve_defaults(C.Args(arch=arch, bf16=bf16, hidden_dim=64, num_slots=5, encoder="small"))
        encoder, transition = C.build_model(args, (3, 50, 50), 20, torch.device("cpu"))
        optimizer = C.make_optimizer(encoder, transition, args)
        terms, z, h = C.step_losses(encoder, transition, obs, next_obs, actions, neg_idx, args, 2.0 / 5)
        assert all(t.dtype == torch.float32 for t in (z, h, *terms.values()))
        losses[bf16] = loss = sum(terms.values())
        loss.backward()
        optimizer.step()
    assert abs(losses[True] / losses[False] - 1) < 0.01, (losses[True].item(), losses[False].item())
    assert losses[True] != losses[False]  # the matmuls did run in bfloat16
    tensors = [*encoder.parameters(), *transition.parameters(), *encoder.buffers()]
    assert all(t.dtype == torch.float32 for t in tensors if t.dtype != torch.long)
    assert all(p.grad.dtype == torch.float32 for p in [*encoder.parameters(), *transition.parameters()])
    assert all(v.dtype == torch.float32 for st in optimizer.state.values() for k, v in st.items() if k != "step")


@pytest.mark.slow
def test_bf16_run_warns_where_the_cpu_has_no_bf16_units(run_script, tmp_path):
    # one training step: emulated bfloat16 (AVX2) takes seconds a step even at this size
    flags = ["--epochs", "1", "--batch-size", "100", "--hidden-dim", "64", "--eval-episodes", "40", "--train-episodes", "1"]
    proc = run_script("cwm_plsm.py", "--env", "shapes", *flags, "--encoder", "small", "--bf16", "--run-dir", str(tmp_path))
    summary = check_summary(tmp_path, "shapes", True)
    assert summary["args"]["bf16"] is True and summary["global_step"] == 100
    emulated = not {"avx512_bf16", "amx_bf16"} & set(summary["machine"]["isa"])
    assert ("warning: this CPU has no bfloat16 matrix units" in proc.stdout) is emulated, proc.stdout[:500]
    assert proc.stdout.splitlines()[0].startswith(f"machine: cpu {summary['machine']['cpu']}, isa ")


@pytest.mark.parametrize("kind", ["cnn", "small", "medium", "large"])
def test_channels_last_encoders_compute_what_nchw_does(kind, monkeypatch):
    """The encoders take channels_last input where it is faster (paper CNN, medium and large extractors) and NCHW for
    the small extractor. Both layouts compute the same function: in float64 the latents and every gradient agree to
    rounding; in float32 the latents agree to 1e-5 and the gradients to 5% of their norm, + 1e-5 (BatchNorm and ReLU amplify
    rounding there). A hook checks that the CNN really receives the layout that the flag asks for."""
    torch.manual_seed(0)
    shape = (6, 50, 50)
    enc = C.Encoder(shape, "cnn", 0, 64, 8) if kind == "cnn" else C.SlotEncoder(shape, kind, 3, 4, 64)
    assert enc.channels_last == (kind != "small")
    seen = []
    enc.cnn.register_forward_pre_hook(lambda m, inp: seen.append(inp[0].is_contiguous(memory_format=torch.channels_last)))
    obs = torch.randint(0, 256, (8, *shape), dtype=torch.uint8)

    def run():
        out = {}
        for layout in (False, True):
            enc.channels_last = layout
            enc.zero_grad()
            z = enc(obs)
            z.pow(2).sum().backward()
            out[layout] = z.detach(), [p.grad.clone() for p in enc.parameters()]
        assert seen[-2:] == [False, True]
        return out

    out = run()
    torch.testing.assert_close(out[True][0], out[False][0], rtol=1e-4, atol=1e-5)
    for g_cl, g in zip(out[True][1], out[False][1]):
        assert (g_cl - g).norm() <= 5e-2 * g.norm() + 1e-5  # a bias before BatchNorm has a true gradient of 0
    to_float = C.conv_input
    monkeypatch.setattr(C, "conv_input", lambda o, channels_last: to_float(o, channels_last).double())
    enc.double()
    out = run()
    torch.testing.assert_close(out[True][0], out[False][0], rtol=1e-10, atol=1e-12)
    for g_cl, g in zip(out[True][1], out[False][1]):
        torch.testing.assert_close(g_cl, g, rtol=1e-9, atol=1e-12)


OTHER_SCRIPTS = ("tdmpc_plsm.py", "tdmpc2_plsm.py", "spr_plsm.py", "repo_plsm.py")
VERSION = "not a checkpoint of this version of cwm_plsm.py (made by another script or an older version)"


def read_only_dir(tmp_path) -> Path:
    """A folder this process cannot write to: /sys for root (chmod does not stop root), else a chmod 500 folder."""
    if os.geteuid() == 0:
        return Path("/sys")
    (tmp_path / "ro").mkdir(mode=0o500)
    return tmp_path / "ro"


@pytest.fixture(scope="module")
def checkpoint_files(tmp_path_factory):
    """name -> (path, the end of the expected message, or None: a good file) for every kind of bad checkpoint file."""
    d = tmp_path_factory.mktemp("checkpoints")
    args = C.resolve_defaults(C.Args(hidden_dim=16, encoder="small"))
    encoder, transition = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
    model = {
        "args": dataclasses.asdict(args),
        "encoder": encoder.state_dict(),
        "transition": transition.state_dict(),
        "obs_shape": [3, 50, 50],
        "num_actions": 36,
        "global_step": 0,
        "kept_epoch": None,
    }
    state = {
        **model,
        "optimizer": C.make_optimizer(encoder, transition, args).state_dict(),
        "rng": C.rng_state(),
        "epoch": 1,
        "step": 1,
        "skipped": 0,
        "train_time": 1.0,
        "best": None,
    }
    C.save_checkpoint(d / "model.pt", model)
    C.save_checkpoint(d / "checkpoint.pt", state)
    (d / "folder.pt").mkdir()
    (d / "corrupt.pt").write_bytes(b"not a checkpoint")
    (d / "empty.pt").write_bytes(b"")
    (d / "truncated.pt").write_bytes((d / "model.pt").read_bytes()[:1000])
    torch.save([1, 2], d / "list.pt")
    torch.save({"weights": torch.zeros(3)}, d / "dict.pt")
    older = {k: v for k, v in state["args"].items() if k != "skip_nonfinite"}  # an older version lacked a flag
    torch.save({**state, "args": older}, d / "older.pt")
    torch.save({**state, "args": [1]}, d / "args-not-a-dict.pt")
    corrupt = "corrupt, or not a checkpoint ("
    files = {
        "model": (d / "model.pt", None), "checkpoint": (d / "checkpoint.pt", None),
        "missing": (d / "missing.pt", "cannot read it (No such file or directory)"),
        "folder": (d / "folder.pt", "cannot read it (Is a directory)"),
        "corrupt": (d / "corrupt.pt", corrupt), "empty": (d / "empty.pt", corrupt), "truncated": (d / "truncated.pt", corrupt),
        **{name: (d / f"{name}.pt", VERSION) for name in ("list", "dict", "older", "args-not-a-dict")},
    }  # fmt: skip
    for script in OTHER_SCRIPTS:  # this script's keys, so that only the script key or the args' names tell
        other = {**state, "args": dataclasses.asdict(importlib.import_module(script[:-3]).Args())}
        torch.save({"script": script, **other}, d / f"{script}.pt")
        torch.save(other, d / f"{script}-unmarked.pt")  # made before the "script" key: caught by its args' names
        files[script] = (d / f"{script}.pt", f"made by {script}, not cwm_plsm.py")
        files[f"{script}-unmarked"] = (d / f"{script}-unmarked.pt", VERSION)
    return files


@pytest.mark.parametrize("flag,keys", [("--checkpoint", C.EVAL_KEYS), ("--resume", C.STATE_KEYS)])
def test_every_bad_checkpoint_ends_in_one_line(checkpoint_files, flag, keys, request):
    """model.pt / checkpoint.pt files that are missing, folders, corrupt, empty, cut short, not dicts, an older
    version's, or another script's: one line naming the flag, the path and the problem; and a real checkpoint of
    another script where conftest.py makes them (the session fixture other_checkpoints). --eval-only takes a model.pt
    or a checkpoint.pt; --resume only a checkpoint.pt."""
    cases = dict(checkpoint_files)
    if flag == "--resume":
        cases["model"] = (cases["model"][0], VERSION)  # a model.pt holds no training state
    try:
        others = request.getfixturevalue("other_checkpoints")
    except pytest.FixtureLookupError:
        others = {}
    for i, path in enumerate(others.values() if isinstance(others, dict) else others):
        cases[f"real-{i}"] = (Path(path), "real")
    for name, (path, problem) in cases.items():
        if problem is None:
            assert C.read_checkpoint(path, flag, keys)["script"] == "cwm_plsm.py"
            continue
        with pytest.raises(SystemExit) as err:
            C.read_checkpoint(path, flag, keys)
        text = str(err.value)
        assert text.startswith(f"cwm_plsm.py: error: {flag} {path}: ") and "\n" not in text, (name, text)
        if problem == "real":  # a real file of another script
            assert re.search(r": (made by \w+\.py, not cwm_plsm.py|not a checkpoint of this version)", text), text
        elif problem.endswith("("):
            assert problem in text and text.endswith(")"), (name, text)
        else:
            assert text.endswith(problem), (name, text)


@pytest.mark.slow
def test_eval_only_of_a_checkpoint_pt_evaluates_its_model(checkpoint_files, run_script, tmp_path):
    """--eval-only --checkpoint RUN/checkpoint.pt works as with a model.pt, and prints the evaluation table as training
    does; another script's file ends in one line and creates no run dir."""
    path = checkpoint_files["checkpoint"][0]
    proc = run_script(
        "cwm_plsm.py", "--eval-only", "--checkpoint", str(path), "--eval-episodes", "40", "--run-dir", str(tmp_path / "e")
    )
    s = check_summary(tmp_path / "e", "shapes", plsm=True)
    assert s["args"]["encoder"] == "small" and s["global_step"] == 0
    table = [line for line in proc.stdout.splitlines() if re.match(r"eval +(1|5|10) +[\d.]+% +[\d.]+%$", line)]
    assert len(table) == 3 and "evaluation           horizon   Hits@1      MRR" in proc.stdout
    other = checkpoint_files["tdmpc_plsm.py"][0]
    proc = run_script("cwm_plsm.py", "--eval-only", "--checkpoint", str(other), "--run-dir", str(tmp_path / "o"), check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and not (tmp_path / "o").exists()
    assert proc.stderr.strip() == f"cwm_plsm.py: error: --checkpoint {other}: made by tdmpc_plsm.py, not cwm_plsm.py"


def test_every_data_path_ends_in_one_line(tmp_path):
    """--dsprites-path, --movi-dir, --data-dir and --run-dir: missing, a file or a folder where the other is needed,
    corrupt or foreign contents, read-only: one line naming the flag and the path (checked before any work where the
    path alone tells; else when the data is read), and nothing left behind."""
    from PIL import Image

    d = tmp_path
    (d / "file").write_text("")
    (d / "corrupt.npz").write_bytes(b"junk junk junk")
    (d / "empty.npz").write_bytes(b"")
    np.savez(d / "foreign.npz", other=np.zeros(3))
    np.savez(d / "small.npz", imgs=np.zeros((3, 64, 64), np.uint8))
    for name, frames, bad in (("short", 5, False), ("broken", 24, True), ("good", 24, False)):
        for split in ("train", "validation"):
            (d / name / split / "0").mkdir(parents=True)
            for i in range(frames):
                f = d / name / split / "0" / f"{i:02d}.png"
                f.write_bytes(b"not a png") if bad and i == 3 else Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(f)
    (d / "empty" / "train").mkdir(parents=True)
    (d / "empty" / "validation").mkdir()
    (d / "half" / "train").mkdir(parents=True)
    ro = read_only_dir(tmp_path)
    tiny, long = dict(train_episodes=2, eval_episodes=2, data_dir=str(d / "cache")), "x" * 300
    checked = [  # (Args, the message after "cwm_plsm.py: error: ") of check_args
        (dict(dsprites_path=str(d / "no.npz")), f"--dsprites-path {d / 'no.npz'}: does not exist"),
        (dict(dsprites_path=str(d)), f"--dsprites-path {d}: is a directory"),
        (dict(env="movi", movi_dir=str(d / "no")), f"--movi-dir {d / 'no'}: does not exist"),
        (dict(dsprites_path=str(d / long)), f"--dsprites-path {d / long}: does not exist"),  # a name too long: no OSError
        (dict(env="movi", movi_dir=str(d / long)), f"--movi-dir {d / long}: does not exist"),
        (dict(env="movi", movi_dir=str(d / "file")), f"--movi-dir {d / 'file'}: is a file"),
        (dict(env="movi", movi_dir=str(d / "half")), f"--movi-dir {d / 'half'}: lacks train/ or validation/"),
        (dict(data_dir=str(d / "file")), f"--data-dir {d / 'file'}: it is a file, not a directory"),
        (dict(data_dir=str(d / "file" / "sub")), f"--data-dir {d / 'file' / 'sub'}: {d / 'file'} is a file, not a directory"),
        (dict(run_dir=str(d / "file")), f"--run-dir {d / 'file'}: it is a file, not a directory"),
        (dict(run_dir=str(d / "file" / "run")), f"--run-dir {d / 'file' / 'run'}: {d / 'file'} is a file, not a directory"),
        (dict(run_dir=str(ro / "run")), f"--run-dir {ro / 'run'}: cannot create files in {ro} ("),
    ]
    loaded = [  # (Args, the message) of load_split: the data is read
        (
            dict(env="dsprites", dsprites_path=str(d / "corrupt.npz")),
            f"--dsprites-path {d / 'corrupt.npz'}: not a dSprites .npz",
        ),
        (dict(env="dsprites", dsprites_path=str(d / "empty.npz")), f"--dsprites-path {d / 'empty.npz'}: not a dSprites .npz"),
        (dict(env="dsprites", dsprites_path=str(d / "foreign.npz")), f"--dsprites-path {d / 'foreign.npz'}: not a dSprites"),
        (dict(env="dsprites", dsprites_path=str(d / "small.npz")), f"--dsprites-path {d / 'small.npz'}: its imgs array has"),
        (dict(env="movi", movi_dir=str(d / "empty")), f"--movi-dir {d / 'empty' / 'validation'}: no video folders in it"),
        (dict(env="movi", movi_dir=str(d / "short")), f"--movi-dir {d / 'short' / 'validation' / '0'}: 5 frames, and a video"),
        (
            dict(env="movi", movi_dir=str(d / "broken")),
            f"--movi-dir {d / 'broken' / 'validation' / '0' / '03.png'}: not a readable image (UnidentifiedImageError)",
        ),
    ]
    for overrides, message in checked + loaded:
        args = C.resolve_defaults(C.Args(**{**tiny, **overrides}))
        with pytest.raises(SystemExit) as err:
            C.check_args(args)
            C.load_split(args, "eval")
        text = str(err.value)
        assert text.startswith(f"cwm_plsm.py: error: {message}") and "\n" not in text, (overrides, text)
    assert not (d / "file" / "run").exists() and not (ro / "run").exists()
    good = C.resolve_defaults(C.Args(env="movi", movi_dir=str(d / "good"), **tiny))
    C.check_args(good)
    assert C.load_split(good, "eval").frames.shape == (1, 14, 3, 64, 64)


@pytest.mark.slow
def test_bad_files_from_the_shell_leave_nothing_behind(checkpoint_files, run_script, tmp_path):
    """As a user sees them: one line, no traceback, the run dir as it was (--resume) or not created at all."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = sorted(run.iterdir())
    proc = run_script("cwm_plsm.py", "--resume", "--run-dir", str(run), check=False)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and sorted(run.iterdir()) == before
    message = f"cwm_plsm.py: error: --resume {run / 'checkpoint.pt'}: corrupt, or not a checkpoint ("
    assert proc.stderr.strip().startswith(message) and "\n" not in proc.stderr.strip(), proc.stderr
    (tmp_path / "corrupt.npz").write_bytes(b"junk")
    proc = run_script(
        "cwm_plsm.py",
        "--env",
        "dsprites",
        "--dsprites-path",
        str(tmp_path / "corrupt.npz"),
        *TINY,
        "--run-dir",
        str(tmp_path / "d"),
        check=False,
    )
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and not (tmp_path / "d").exists()
    assert last.startswith(f"cwm_plsm.py: error: --dsprites-path {tmp_path / 'corrupt.npz'}: not a dSprites .npz"), last


@pytest.mark.slow
def test_read_only_data_dir_runs_from_memory(run_script, tmp_path):
    """--data-dir where nothing can be written (was: datasets.py's OSError traceback from the cache write): the run
    generates its data, says so in one warning line per set, and ends as usual with nothing written there."""
    ro = read_only_dir(tmp_path)
    proc = run_script(
        "cwm_plsm.py", "--env", "heart", *TINY, "--data-dir", str(ro / "plsm_cache"), "--run-dir", str(tmp_path / "run")
    )
    check_summary(tmp_path / "run", "heart", plsm=True)
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning: cannot write the dataset cache")]
    assert len(warnings) == 2 and "Traceback" not in proc.stderr and not (ro / "plsm_cache").exists(), proc.stderr
    assert all("using the data in memory" in w and "--data-dir" in w for w in warnings)


def test_docs_show_every_plsm_line_in_cleanrl_order():
    """docs/cwm_plsm.md lists `grep "# PLSM:" cwm_plsm.py` exactly, every marker says what it marks, and the page has
    CleanRL's sections in order."""
    source = [line for line in (ROOT / "cwm_plsm.py").read_text().splitlines() if "# PLSM:" in line]
    assert len(source) >= 16 and all(re.search(r"# PLSM: \w", line) for line in source), source
    docs = (ROOT / "docs" / "cwm_plsm.md").read_text()
    block = docs.split("### Every `# PLSM:` line")[1].split("```text\n", 1)[1].split("\n```", 1)[0]
    assert block.splitlines() == source
    sections = [
        "## Overview",
        "## Usage",
        "## Logged metrics",
        "## Implementation details and deviations from the reference",
        "## Results",
        "## Measurement log",
    ]
    assert [line for line in docs.splitlines() if line.startswith("## ")] == sections
