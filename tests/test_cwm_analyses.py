import dataclasses
import json
import math
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import cwm_analyses as A

C = A.C  # cwm_plsm, as the analyses import it

TINY = "--encoder small --epochs 1 --train-episodes 8 --eval-episodes 40 --hidden-dim 64 --batch-size 64"


def test_action_variance_separates_state_invariant_from_random_dynamics():
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 9, 2000)
    effects = rng.normal(size=(9, 50))
    invariant = effects[actions] + 0.01 * rng.normal(size=(2000, 50))  # each action has one effect in every state
    state_dependent = rng.normal(size=(2000, 50))  # the effect is unrelated to the action
    assert A.action_variance_explained(invariant, actions) > 0.99
    assert A.action_variance_explained(state_dependent, actions) < 0.02
    assert A.action_variance_explained(effects[actions], actions) == pytest.approx(1.0)


def test_ridge_r2():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(1000, 10))
    Y = np.stack([X @ rng.normal(size=10), rng.normal(size=1000)], axis=1)  # one decodable column, one noise
    r2 = A.ridge_r2(X, Y)
    assert r2[0] > 0.99 and abs(r2[1]) < 0.05


def test_pca2_keeps_the_main_axes():
    x = np.zeros((50, 5))
    x[:, 0], x[:, 3] = np.linspace(-5, 5, 50), np.sin(np.arange(50))
    p = A.pca2(x)
    assert p.shape == (50, 2) and abs(abs(np.corrcoef(p[:, 0], x[:, 0])[0, 1]) - 1) < 1e-3


@pytest.mark.slow
def test_decode_and_norms_commands(run_script, tmp_path):
    flags = ["--env", "dsprites", *TINY.split(), "--save-model"]
    run_script("cwm_plsm.py", *flags, "--run-dir", str(tmp_path / "plsm"))
    run_script("cwm_plsm.py", *flags, "--no-plsm", "--run-dir", str(tmp_path / "cwm"))
    run_script(
        "benchmarks/cwm_analyses.py", "decode", "--checkpoint", str(tmp_path / "plsm/model.pt"), "--eval-episodes", "200"
    )
    dec = json.loads((tmp_path / "plsm" / "decode.json").read_text())
    assert set(dec) == {"z", "h", "h | action on that sprite", "h | action on another sprite"}
    assert all(np.isfinite(v["mean"]) and v["mean"] <= 1 for v in dec.values())
    run_script(
        "benchmarks/cwm_analyses.py",
        "norms",
        "--plsm",
        str(tmp_path / "plsm/model.pt"),
        "--cwm",
        str(tmp_path / "cwm/model.pt"),
        "--eval-episodes",
        "100",
    )
    nrm = json.loads((tmp_path / "plsm" / "norms.json").read_text())
    assert nrm["h_over_z"] == pytest.approx(nrm["h_norm_plsm"] / nrm["z_norm_cwm"]) and nrm["h_norm_plsm"] > 0
    assert len(nrm["dynamics_frobenius_plsm"]) == len(nrm["dynamics_frobenius_cwm"]) == 3
    bad = run_script("benchmarks/cwm_analyses.py", "decode", "--checkpoint", str(tmp_path / "cwm/model.pt"), check=False)
    assert bad.returncode != 0 and "flat PLSM model trained on dsprites" in bad.stderr


@pytest.mark.slow
def test_latent_pictures_command(run_script, tmp_path):
    run_script("benchmarks/cwm_analyses.py", "latent-pictures", "--out", str(tmp_path), "--flags", TINY)
    res = json.loads((tmp_path / "latent_pictures.json").read_text())
    for key in ("heart_cwm_action_variance_explained", "heart_plsm_action_variance_explained"):
        assert 0 <= res[key] <= 1
    assert all(res[f"wall_{m}_latent_spread"] > 0 for m in ("no", "l1", "l2", "plsm"))
    for png in ("heart_deltas.png", "wall_latents.png"):
        assert (tmp_path / png).stat().st_size > 10_000


@pytest.mark.slow
def test_generalization_command(run_script, tmp_path):
    proc = run_script(
        "benchmarks/cwm_analyses.py", "generalization", "--env", "shapes", "--out", str(tmp_path), "--flags", TINY
    )
    # each training run's progress lines reach the terminal (they were discarded: hours without output at full size)
    assert sum(" for training" in line for line in proc.stdout.splitlines()) >= 2  # PLSM and CWM: one epoch each
    res = json.loads((tmp_path / "generalization_shapes.json").read_text())
    assert set(res) == {f"{c}_{m}" for c in ["eval", *(f"eval_objects_{k}" for k in range(1, 8))] for m in ("plsm", "cwm")}
    assert all(0 <= v <= 1 for r in res.values() for v in r.values())
    assert (tmp_path / "generalization_shapes.png").stat().st_size > 10_000


def test_compare_table(tmp_path):
    import cwm_compare

    for model, name, hits in (("plsm", "plsm", (0.9, 0.8)), ("cwm", "cwm", (0.5, 0.7))):
        for seed, h in zip((1, 2), hits):
            run = tmp_path / f"shapes__{model}__{seed}"
            run.mkdir()
            res = {str(k): {"hits_at_1": h, "mrr": h} for k in (1, 5, 10)}
            (run / "summary.json").write_text(json.dumps({"model": name, "eval": res, "wall_time_s": 120.0}))
    lines = cwm_compare.table(tmp_path, ["shapes"], [1, 2]).splitlines()
    assert lines[2] == "| shapes | plsm (n=2) | 85.0 ± 5.0 | 85.0 ± 5.0 | 85.0 ± 5.0 | 85.0 ± 5.0 | 2.0 |"
    assert lines[3].startswith("| shapes | cwm (n=2) | 60.0 ± 10.0 |")
    one_seed = cwm_compare.table(tmp_path, ["shapes"], [1]).splitlines()
    assert one_seed[2] == "| shapes | plsm (n=1) | 90.0 | 90.0 | 90.0 | 90.0 | 2.0 |"  # no spread from one seed


def test_weights_that_do_not_fit_or_are_not_finite(tmp_path):
    args = C.resolve_defaults(C.Args(hidden_dim=16))
    encoder, transition = C.build_model(args, (3, 50, 50), 36, torch.device("cpu"))
    saved = {
        "args": dataclasses.asdict(args),
        "obs_shape": [3, 50, 50],
        "num_actions": 36,
        "encoder": encoder.state_dict(),
        "transition": transition.state_dict(),
    }
    cases = {
        "foreign": ({"args": {**saved["args"], "hidden_dim": 32}}, "its encoder does not fit the model"),
        "nonfinite": (
            {"transition": {k: v * math.nan for k, v in saved["transition"].items()}},
            "non-finite weights in its transition",
        ),
    }
    for name, (change, message) in cases.items():
        torch.save({**saved, **change}, tmp_path / f"{name}.pt")
        with pytest.raises(SystemExit) as stop:
            A.load_model(tmp_path / f"{name}.pt", torch.device("cpu"))
        assert str(stop.value).startswith(f"cwm_plsm.py: error: --checkpoint {tmp_path / name}.pt: {message}"), str(stop.value)
    torch.save(saved, tmp_path / "good.pt")
    loaded, _, _ = A.load_model(tmp_path / "good.pt", torch.device("cpu"))
    assert all(torch.equal(v, encoder.state_dict()[k]) for k, v in loaded.state_dict().items())
