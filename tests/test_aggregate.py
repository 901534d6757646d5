import csv
import json
import math
import os
import statistics
import sys
from pathlib import Path

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import aggregate as A
import sweep as S

PAPER = json.loads((ROOT / "benchmarks" / "paper_results.json").read_text())


def write_run(root: Path, script: str, env: str, seed: int, plsm: bool, **fields) -> Path:
    run_dir = root / f"{Path(script).stem}" / f"{env}__{'plsm' if plsm else 'baseline'}__{seed}"
    run_dir.mkdir(parents=True)
    summary = {
        "script": script,
        "env": env,
        "seed": seed,
        "plsm": plsm,
        "beta": 0.1,
        "global_step": 100,
        "wall_time_s": 1.0,
        "sps": 1.0,
        "args": {},
        **fields,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


def cwm_eval(h1: float, mrr1: float, h10: float) -> dict:
    return {"1": {"hits_at_1": h1, "mrr": mrr1}, "10": {"hits_at_1": h10, "mrr": h10}}


def md_row(text: str, *first_cells: str) -> list[str]:
    """The cells of the Markdown row that starts with these cells."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[: len(first_cells)] == list(first_cells):
            return cells
    raise AssertionError(f"no row {first_cells} in\n{text}")


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 2000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_statistics_by_hand():
    m, sem = A.mean_sem([1.0, 2.0, 6.0])
    assert m == 3.0 and sem == pytest.approx(math.sqrt(7) / math.sqrt(3))  # sample variance (4 + 1 + 9) / 2 = 7
    m, half = A.mean_ci([100.0, 200.0, 300.0])
    assert m == 200.0 and half == pytest.approx(4.302653 * 100 / math.sqrt(3), rel=1e-6)  # t(0.975, 2) = 4.302653
    assert math.isnan(A.mean_sem([5.0])[1]) and A.fmt(5.0, math.nan) == "5.00" and A.fmt(math.nan) == "—"


def test_cwm_tables_by_hand(tmp_path):
    for seed, (h1, h10) in enumerate([(0.9, 0.6), (0.8, 0.5), (0.7, 0.4)], 1):
        write_run(
            tmp_path,
            "cwm_plsm.py",
            "shapes",
            seed,
            True,
            model="plsm",
            args={"num_objects": 9},
            eval=cwm_eval(h1, 0.95, h10),
            eval_noise_0_1=cwm_eval(0.5, 0.5, 0.5),
        )
        write_run(
            tmp_path,
            "cwm_plsm.py",
            "shapes",
            seed,
            False,
            model="cwm",
            args={"num_objects": 9},
            eval=cwm_eval(0.5, 0.6, 0.1 * seed),
        )
    for seed in (1, 2):  # the App. H slots row, with the paper's number beside it
        write_run(
            tmp_path,
            "cwm_plsm.py",
            "cubes",
            seed,
            True,
            model="cswm-plsm",
            args={"num_objects": 9},
            eval=cwm_eval(1.0, 1.0, 0.98 + 0.01 * seed),
        )
        write_run(
            tmp_path, "cwm_plsm.py", "cubes", seed, False, model="cswm", args={"num_objects": 9}, eval=cwm_eval(1.0, 1.0, 0.96)
        )
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out")))
    text = (out / "results.md").read_text()
    # Hits@1 at H=1: PLSM 0.9, 0.8, 0.7 -> 80.00 +- std 10 / sqrt(3) = 5.77; baseline 0.5 x 3 -> 50.00 +- 0.00
    assert md_row(text, "shapes 9", "CWM / PLSM", "eval", "1")[4:9] == [
        "80.00 ± 5.77",
        "50.00 ± 0.00",
        "95.00 ± 0.00",
        "60.00 ± 0.00",
        "3 / 3",
    ]
    # H=10: PLSM 0.6, 0.5, 0.4 -> 50.00 +- 5.77; baseline 0.1, 0.2, 0.3 -> 20.00 +- 5.77
    assert md_row(text, "shapes 9", "CWM / PLSM", "eval", "10")[4:6] == ["50.00 ± 5.77", "20.00 ± 5.77"]
    assert md_row(text, "shapes 9", "CWM / PLSM", "eval_noise_0_1", "1")[4:6] == ["50.00 ± 0.00", "—"]
    # slots: PLSM 0.99, 1.00 -> 99.50 +- 0.50; C-SWM 96.00; the paper's 99.05 +- 0.18 vs 97.45 +- 1.30 at H=10 only
    row = md_row(text, "cubes 9", "C-SWM / C-SWM+PLSM", "eval", "10")
    assert row[4:6] == ["99.50 ± 0.50", "96.00 ± 0.00"] and row[9:] == ["99.05 ± 0.18", "97.45 ± 1.30"]
    assert md_row(text, "cubes 9", "C-SWM / C-SWM+PLSM", "eval", "1")[9:] == ["—", "—"]
    rows = read_csv(out / "cwm.csv")
    r = next(r for r in rows if r["dataset"] == "shapes 9" and r["eval"] == "eval" and r["horizon"] == "1")
    assert float(r["plsm_hits_at_1_mean"]) == pytest.approx(0.8) and float(r["plsm_hits_at_1_sem"]) == pytest.approx(
        0.1 / math.sqrt(3)
    )
    assert r["plsm_n"] == "3" and r["paper_plsm_hits_at_1_mean"] == ""
    assert is_png(out / "cwm_hits_vs_horizon.png")


def test_dmc_tables_and_curves_by_hand(tmp_path):
    for seed, ret in enumerate([100.0, 200.0, 300.0], 1):
        curve = [[0, 0.0], [500, ret / 2], [1000, ret]]
        write_run(
            tmp_path, "tdmpc_plsm.py", "acrobot-swingup", seed, True, global_step=1000, eval_return_mean=ret, eval_curve=curve
        )
        write_run(
            tmp_path,
            "tdmpc_plsm.py",
            "acrobot-swingup",
            seed,
            False,
            global_step=1000,
            eval_return_mean=50.0,
            eval_curve=[[0, 0.0], [1000, 50.0]],
        )
        write_run(
            tmp_path,
            "repo_plsm.py",
            "hopper-stand",
            seed,
            True,
            global_step=2000,
            eval_return_mean=10.0 * seed,
            eval_curve=[[1000, 1.0], [2000, 10.0 * seed]],
        )
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out")))
    text = (out / "results.md").read_text()
    # 100, 200, 300: mean 200, 95% CI half-width t(0.975, 2) * 100 / sqrt(3) = 248.4; the paper's reference beside it
    row = md_row(text, "acrobot-swingup", "1,000")
    assert row[2:5] == ["200.0 ± 248.4", "50.0 ± 0.0", "3 / 3"] and row[5:] == ["380 ± 33 (n=3)", "342 ± 54 (n=5)"]
    assert md_row(text, "hopper-stand", "2,000")[2:5] == ["20.0 ± 24.8", "—", "3 / 0"]
    r = read_csv(out / "tdmpc_plsm.csv")[0]
    assert float(r["plsm_ci95"]) == pytest.approx(4.302653 * 100 / math.sqrt(3), rel=1e-6)
    assert float(r["paper_tdmpc_1M_mean"]) == 380 and r["baseline_n"] == "3"
    assert is_png(out / "tdmpc_plsm_curves.png") and is_png(out / "repo_plsm_curves.png")
    # curves: seeds are interpolated onto the union of their steps
    x, m, half = A.band([[(0, 0.0), (1000, 100.0)], [(0, 0.0), (500, 100.0), (1000, 300.0)]])
    assert list(x) == [0, 500, 1000] and list(m) == [0.0, 75.0, 200.0] and half[0] == 0.0


def test_curves_from_tensorboard(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    run_dir = write_run(tmp_path, "tdmpc_plsm.py", "cartpole-swingup", 1, True, eval_return_mean=9.0, eval_curve=[[1, 9.0]])
    writer = SummaryWriter(str(run_dir))
    for step, value in ((100, 1.0), (200, 2.0), (200, 4.0)):
        writer.add_scalar("eval/episodic_return", value, step)
    writer.close()
    (s,) = A.load_runs([tmp_path])
    assert A.read_curve(s, "auto") == [(100.0, 1.0), (200.0, 3.0)]  # one point per step: the mean of its values
    assert A.read_curve(s, "summary") == [(1.0, 9.0)]


def atari_runs(root: Path) -> None:
    # Pong (random -20.7, human 14.6) and Breakout (random 1.7, human 30.5), 2 seeds each
    for seed, (pong, breakout) in enumerate([(1.0, 15.7), (3.0, 17.7)], 1):
        write_run(root, "spr_plsm.py", "Pong", seed, True, eval_return_mean=pong)
        write_run(root, "spr_plsm.py", "Breakout", seed, True, eval_return_mean=breakout)
        write_run(root, "spr_plsm.py", "Pong", seed, False, eval_return_mean=-10.7)
        write_run(root, "spr_plsm.py", "Breakout", seed, False, eval_return_mean=8.9)


def test_atari_hns_table_by_hand(tmp_path):
    atari_runs(tmp_path)
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out"), rliable=False))
    text = (out / "results.md").read_text()
    # Pong: PLSM 1, 3 -> 2.0 +- 1.0, HNS (2 + 20.7) / 35.3 = 0.643 +- 1 / 35.3 = 0.028; SPR -10.7 -> 10 / 35.3 = 0.283
    assert md_row(text, "Pong")[1:8] == [
        "-20.7",
        "14.6",
        "-10.7 ± 0.0",
        "2.0 ± 1.0",
        "0.283 ± 0.000",
        "0.643 ± 0.028",
        "2 / 2",
    ]
    # Breakout: PLSM 16.7 -> (16.7 - 1.7) / 28.8 = 0.521 +- 1 / 28.8 = 0.035; SPR 8.9 -> 7.2 / 28.8 = 0.250
    assert md_row(text, "Breakout")[3:7] == ["8.9 ± 0.0", "16.7 ± 1.0", "0.250 ± 0.000", "0.521 ± 0.035"]
    # the paper's columns: Pong SPR -5.4, SPR+PLSM 1.1 -> HNS 15.3 / 35.3 = 0.433 and 21.8 / 35.3 = 0.618
    assert md_row(text, "Pong")[8:] == ["-5.4", "1.1", "0.433", "0.618"]
    # mean HNS over the 2 games: SPR (0.28329 + 0.25) / 2 = 0.267, SPR+PLSM (0.64306 + 0.52083) / 2 = 0.582;
    # the paper's mean over its 26 games: 0.616 and 0.671
    assert md_row(text, "**mean HNS**")[5:7] == ["0.267", "0.582"] and md_row(text, "**mean HNS**")[10:] == ["0.616", "0.671"]
    rows = {r["game"]: r for r in read_csv(out / "atari_per_game.csv")}
    assert float(rows["Pong"]["hns_spr_plsm_mean"]) == pytest.approx(22.7 / 35.3)
    assert float(rows["Breakout"]["hns_spr_plsm_sem"]) == pytest.approx(1 / 28.8)
    assert is_png(out / "atari_hns_difference.png") and not (out / "atari_rliable.png").exists()


def test_atari_skips_a_run_whose_evaluation_was_cut_short(tmp_path, capsys):
    atari_runs(tmp_path)  # and a third PLSM seed of Pong, evaluated with --eval-max-steps below 27k: no HNS
    write_run(tmp_path, "spr_plsm.py", "Pong", 3, True, eval_return_mean=20.0, eval_truncated=4, human_normalized_score=None)
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out"), rliable=False))
    assert md_row((out / "results.md").read_text(), "Pong")[4:8] == ["2.0 ± 1.0", "0.283 ± 0.000", "0.643 ± 0.028", "2 / 2"]
    assert "Pong__plsm__3: 4 evaluation episodes were cut short; skipped" in capsys.readouterr().err


def test_atari_rliable_aggregates(tmp_path):
    pytest.importorskip("rliable")
    atari_runs(tmp_path)
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out"), reps=200))
    rows = {(r["metric"], r["algorithm"]): r for r in read_csv(out / "atari_aggregate.csv")}
    plsm = [22.7 / 35.3 - 1 / 35.3, 22.7 / 35.3 + 1 / 35.3, 15 / 28.8 - 1 / 28.8, 15 / 28.8 + 1 / 28.8]  # the 4 runs' HNS
    assert float(rows[("Mean", "SPR+PLSM")]["point"]) == pytest.approx(statistics.fmean(plsm))
    assert float(rows[("Mean", "SPR")]["point"]) == pytest.approx((10 / 35.3 + 7.2 / 28.8) / 2)
    assert float(rows[("Optimality Gap", "SPR")]["point"]) == pytest.approx(1 - (10 / 35.3 + 7.2 / 28.8) / 2)
    for (metric, _), r in rows.items():
        assert float(r["ci_low"]) <= float(r["point"]) + 1e-9 <= float(r["ci_high"]) + 2e-9, metric
        assert r["runs"] == "2" and r["games"] == "2"
    assert float(rows[("Probability of improvement", "SPR+PLSM,SPR")]["point"]) == 1.0  # every PLSM run beats every SPR run
    text = (out / "results.md").read_text()
    assert md_row(text, "Mean")[3:] == ["0.616", "0.671"] and md_row(text, "P(SPR+PLSM > SPR)")[1].startswith("1.000")
    assert is_png(out / "atari_rliable.png")


def test_atari_without_a_game_of_both_variants(tmp_path):
    pytest.importorskip("rliable")
    write_run(tmp_path, "spr_plsm.py", "Pong", 1, True, eval_return_mean=1.0)
    write_run(tmp_path, "spr_plsm.py", "Breakout", 1, False, eval_return_mean=8.9)
    write_run(tmp_path, "spr_plsm.py", "Boxing", 1, False)  # no final evaluation: left out with a warning
    out = A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out"), reps=50))
    text = (out / "results.md").read_text()
    assert "No game has runs of both variants" in text and md_row(text, "Pong")[3:5] == ["—", "1.0"]
    assert "| Boxing |" not in text


def test_missing_rliable_is_a_clear_error(tmp_path, monkeypatch):
    atari_runs(tmp_path)
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable now raises ImportError
    with pytest.raises(SystemExit, match=r"need rliable .*pip install -e '\.\[sweep\]'.*--no-rliable"):
        A.main(A.Args(runs_dir=(str(tmp_path),), output_dir=str(tmp_path / "out")))


def test_paper_table_agrees_with_spr_plsm_and_its_own_mean_row():
    import spr_plsm

    games = PAPER["atari100k"]["games"]
    assert list(games) == list(spr_plsm.GAMES) and list(games) == list(S.ATARI_100K)
    for game, (random_score, human_score) in spr_plsm.GAMES.items():
        assert (games[game]["random"], games[game]["human"]) == (random_score, human_score), game
        assert spr_plsm.human_normalized_score(game, games[game]["spr"]) == pytest.approx(
            A.hns(games[game]["spr"], random_score, human_score)
        )
    for key, published in PAPER["atari100k"]["mean_hns"].items():  # the table's 'Mean' row re-derived from its games
        if not key.startswith("_"):
            assert statistics.fmean(A.hns(g[key], g["random"], g["human"]) for g in games.values()) == pytest.approx(
                published, abs=5e-4
            ), key
    for key, count in PAPER["atari100k"]["superhuman"].items():
        if not key.startswith("_"):
            assert sum(A.hns(g[key], g["random"], g["human"]) > 1 for g in games.values()) == count, key
    for section in ("atari100k", "cwm_slots", "tdmpc_reference"):
        assert PAPER[section]["source"]


def test_bad_inputs(tmp_path, capsys):
    with pytest.raises(SystemExit, match="no summary.json under"):
        A.main(A.Args(runs_dir=(str(tmp_path),)))
    write_run(tmp_path / "a", "tdmpc_plsm.py", "walker-walk", 1, True, eval_return_mean=1.0, eval_curve=[])
    write_run(tmp_path / "b", "tdmpc_plsm.py", "walker-walk", 1, True, eval_return_mean=2.0, eval_curve=[])
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "summary.json").write_text("{not json")
    runs = A.load_runs([tmp_path])
    assert [s["eval_return_mean"] for s in runs] == [1.0]
    err = capsys.readouterr().err
    assert "repeats" in err and "skipping" in err


def test_tiny_sweep_end_to_end(tmp_path, data_dir, monkeypatch):
    """A real 2-run sweep of cwm_plsm.py (a few seconds each), a re-launch that skips both, and the aggregate table."""
    monkeypatch.setenv("PLSM_DATA_DIR", str(data_dir))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    args = S.Args(
        script="cwm_plsm.py",
        env_ids=["shapes"],
        num_seeds=1,
        run_root=str(tmp_path / "runs"),
        name="e2e",
        extra_flags="--epochs 2 --batch-size 64 --hidden-dim 64 --eval-episodes 40 --train-episodes 4 "
        "--encoder small --no-cuda",
    )
    assert S.main(args) == 0
    assert all(S.status(r) == "done" for r in S.expand(args)) and S.main(args) == 0
    out = A.main(A.Args(runs_dir=(str(tmp_path / "runs" / "e2e"),)))
    assert out == tmp_path / "runs" / "e2e" / "aggregate"
    for h in ("1", "5", "10"):
        row = md_row((out / "results.md").read_text(), "shapes 9", "CWM / PLSM", "eval", h)
        assert row[8] == "1 / 1" and all(0 <= float(c) <= 100 for c in row[4:8])
    assert is_png(out / "cwm_hits_vs_horizon.png") and os.path.getsize(out / "cwm.csv") > 0
