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
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, check_machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import datasets as D
import repo_plsm as R

# A few hundred env steps: 40-step episodes, prefill 40, 2 gradient steps every 40 env steps, batch 4 x chunk 8, H 3
TINY = ["--env", "cartpole-swingup", "--total-timesteps", "240", "--learning-starts", "40", "--train-every", "40",
        "--train-steps", "2", "--batch-size", "4", "--chunk-length", "8", "--horizon", "3", "--episode-length", "40",
        "--eval-freq", "120", "--eval-episodes", "1", "--buffer-size", "1000", "--num-videos", "4", "--video-frames", "30",
        "--deter-size", "32", "--stoch-size", "8", "--hidden-size", "32", "--query-dim", "8"]  # fmt: skip
EVAL_KEYS = ("eval_return_mean", "eval_return_std", "eval_returns", "eval_curve")
CHECKPOINTS = ["--checkpoint-freq", "80", "--checkpoint-buffer"]  # at 80 and 160 env steps, the buffer kept: exact resume


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread per subprocess: tiny models gain nothing from two, and on a shared 2-core machine two threads
    spin against the other jobs (a smoke run took 75 s instead of 13 s)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OMP_NUM_THREADS", "1")
        yield
    torch.set_num_threads(threads)


def tiny_args(**kw) -> R.Args:
    base = dict(env="cartpole-swingup", learning_starts=40, chunk_length=8, batch_size=4, background="none")
    return R.Args(**{**base, **kw})


def summary(run_dir) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def scalars(run_dir) -> dict:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {k: [e.value for e in acc.Scalars(k)] for k in acc.Tags()["scalars"]}


# ---- environment, backgrounds ----------------------------------------------------------------------------------


def test_parse_env():
    assert R.parse_env("cartpole-swingup") == ("cartpole", "swingup")
    assert R.parse_env("cup-catch") == ("ball_in_cup", "catch")
    assert R.parse_env("ball_in_cup-catch") == ("ball_in_cup", "catch")
    assert R.parse_env("finger-turn_hard") == ("finger", "turn_hard")
    assert R.parse_env("finger-turn-hard") == ("finger", "turn_hard")
    assert R.parse_env("point_mass-easy") == ("point_mass", "easy")
    with pytest.raises(
        ValueError, match=r"^--env walker-fly is not a DMC task; did you mean walker-walk or walker-run or walker-stand\?"
    ):
        R.parse_env("walker-fly")


@pytest.mark.parametrize("name,close", [("acrobot-swing", "acrobot-swingup or acrobot-swingup_sparse"),
                                        ("walker_walk", "walker-walk or walker-stand"), ("Walker-Walk", "walker-walk"),
                                        ("cup-catc", "cup-catch or ball_in_cup-catch")])  # fmt: skip
def test_unknown_env_suggests_the_closest_names(name, close):
    """The issue's --env acrobot-swing and --env walker_walk: a did-you-mean, not a 920-character list of every task."""
    with pytest.raises(ValueError) as err:
        R.parse_env(name)
    text = str(err.value)
    assert text.startswith(f"--env {name} is not a DMC task; did you mean {close}") and len(text) < 250, text
    assert text.endswith("(every choice: python repo_plsm.py --help, docs/repo_plsm.md#usage)")
    with pytest.raises(ValueError, match=r"is not a DMC task \(every choice"):  # nothing close: no suggestion
        R.parse_env("xyz")


def test_help_and_docs_list_every_task():
    """The --env docstring (--help) and docs/repo_plsm.md list the suite's tasks, which the error points to."""
    from dm_control import suite

    source = (ROOT / "repo_plsm.py").read_text()
    doc = " ".join(source.split('env: str = "walker-run"')[1].split('"""')[1].split())
    docs = (ROOT / "docs" / "repo_plsm.md").read_text()
    for domain in sorted({d for d, _ in suite.ALL_TASKS}):
        tasks = [t for d, t in suite.ALL_TASKS if d == domain]
        assert domain == "lqr" or f"{domain}: {', '.join(tasks)}" in doc, domain  # --help names lqr as refused
        assert f"| {domain} | {', '.join(f'`{t}`' for t in tasks)}" in docs, domain  # its Usage table


def test_composite_replaces_exactly_the_background():
    value = 77
    env = R.DistractingDMC("cartpole-swingup", 0, [np.full((5, 64, 64), value, np.uint8)], 2, 1000)
    obs = env.reset().transpose(1, 2, 0)
    plain, mask = env.render(plain=True), env.mask()
    np.testing.assert_array_equal(obs[~mask], plain[~mask])  # the robot's pixels are the plain render
    changed = (obs != plain).any(-1)
    assert (obs[changed] == value).all()  # every pixel that differs holds the video's value
    assert changed.mean() > 0.3 and mask[:20].mean() > 0.9  # the sky (top rows) was replaced: a visible share
    ids, types = env.env.physics.render(256, 256, camera_id=0, segmentation=True).transpose(2, 0, 1)
    robot = ((types == 5) & ~env.is_background[ids]).reshape(64, 4, 64, 4).any((1, 3))  # any part of it a robot geom
    assert robot.mean() > 0.02 and not mask[robot].any()


def rendered(env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(plain frame, mask, per-pixel geom ids of a 64x64 segmentation render; -1 the skybox) of a fresh episode."""
    env.reset()
    seg = env.env.physics.render(64, 64, camera_id=env.camera, segmentation=True)
    return env.render(plain=True), env.mask(), np.where(seg[..., 1] == 5, seg[..., 0], -1)


def geom_ids(env, names: tuple) -> list[int]:
    m = env.env.physics.model
    return [i for i in range(m.ngeom) if m.id2name(i, "geom") in names]


@pytest.mark.parametrize("name,floor,share", [("walker-run", "floor", 0.3), ("hopper-stand", "floor", 0.2),
                                              ("cheetah-run", "ground", 0.1)])  # fmt: skip
def test_grey_floor_kept_and_only_the_sky_replaced(name, floor, share):
    """RePo's suite gives these domains a grey grid floor (materials_white_floor.xml) that its blue key never
    touches: the floor, its shadows and reflections stay; the sky becomes video."""
    env = R.DistractingDMC(name, 0, [np.zeros((2, 64, 64), np.uint8)], 2, 1000)
    plain, mask, ids = rendered(env)
    floor_px = np.isin(ids, geom_ids(env, (floor,)))
    assert floor_px.mean() > share and not mask[floor_px].any()  # the floor: a large share, none of it replaced
    grey = np.median(plain[floor_px].astype(int), 0)
    assert np.abs(grey - grey.mean()).max() <= 3  # rendered grey, not the stock blue grid
    assert mask[ids == -1].mean() > 0.9 and mask[:6].mean() > 0.9  # the sky is replaced (edge pixels stay)
    old = R.DistractingDMC(name, 0, [np.zeros((2, 64, 64), np.uint8)], 2, 1000, key="all-planes")
    plain_old, mask_old, _ = rendered(old)
    assert mask_old[floor_px].mean() > 0.9  # the earlier choice: the (blue) floor is replaced too
    stock = np.median(plain_old[floor_px].astype(int), 0)
    assert stock[2] - stock[0] > 10  # and it is the stock blue grid


REACHER_BORDER = ("wall_x", "wall_y", "wall_neg_x", "wall_neg_y")


@pytest.mark.parametrize("name,floor,thin", [("cartpole-swingup", "floor", ("rail1", "rail2")),
                                             ("reacher-easy", "ground", REACHER_BORDER)])  # fmt: skip
def test_blue_floor_replaced_and_thin_geoms_kept(name, floor, thin):
    """On the stock blue floor the key replaces floor and sky; cartpole's rails and reacher's border, a pixel or less
    wide, are drawn by the multisampled RGB render and must stay (a 64x64 segmentation misses the rails)."""
    env = R.DistractingDMC(name, 0, [np.zeros((2, 64, 64), np.uint8)], 2, 1000)
    _, mask, ids = rendered(env)
    floor_px = np.isin(ids, geom_ids(env, (floor,)))
    assert floor_px.mean() > 0.3 and mask[floor_px].mean() > 0.95
    model, physics = env.env.physics.model, env.env.physics
    model.light_castshadow[:], model.mat_reflectance[:] = 0, 0  # so hiding the thin geoms changes only their own pixels
    with_thin = physics.render(64, 64, camera_id=0).astype(int)
    model.geom_group[geom_ids(env, thin)] = 3  # a group MuJoCo does not draw by default
    without = physics.render(64, 64, camera_id=0).astype(int)
    thin_px = np.abs(with_thin - without).max(-1) > 5
    assert thin_px.sum() >= 50 and not mask[thin_px].any()  # every pixel the thin geoms colour is kept
    if name == "cartpole-swingup":
        assert not np.isin(ids, geom_ids(env, thin)).any()  # the rails are thinner than a 64x64 segmentation samples


def test_eval_backgrounds_choose_the_frames(tmp_path):
    kw = dict(background="procedural", num_videos=4, video_frames=6, data_dir=str(tmp_path))
    train, evals = R.background_sets(tiny_args(**kw))
    assert len(train) == 3 and len(evals) == 3 and all(e is t for e, t in zip(evals, train))  # the reference's default
    train2, held = R.background_sets(tiny_args(eval_backgrounds="held-out", **kw))
    assert all((a == b).all() for a, b in zip(train, train2)) and len(held) == 1
    assert not any((h == t).all() for h in held for t in train)  # videos never trained on
    assert R.background_sets(tiny_args(background="none")) == ([], [])


def test_held_out_refuses_a_single_video_folder(tmp_path):
    """datasets.split_videos serves a lone video to both sides: held-out would evaluate on the training video."""
    import cv2

    (tmp_path / "seq").mkdir()
    for i in range(2):
        cv2.imwrite(str(tmp_path / "seq" / f"{i}.png"), np.full((20, 20), 100, np.uint8))
    kw = dict(background="folder", background_dir=str(tmp_path), video_frames=2)
    assert len(R.background_sets(tiny_args(**kw))[0]) == 1  # the training default still runs on it
    with pytest.raises(ValueError, match=f"held-out needs at least 2 videos, one held out: {tmp_path} has 1$"):
        R.background_sets(tiny_args(eval_backgrounds="held-out", **kw))


def test_video_sampled_per_episode_and_advances_each_step():
    # video i shows the value 50 i + frame, so a background pixel tells which video and frame is showing
    videos = [np.broadcast_to((50 * i + np.arange(40))[:, None, None], (40, 64, 64)).astype(np.uint8) for i in range(4)]
    env = R.DistractingDMC("cartpole-swingup", 3, videos, 2, 6)
    starts = []
    for _ in range(6):
        obs, done = env.reset(), False
        values = [int(obs[0, 0, 0])]  # the top-left corner is sky
        while not done:
            obs, _, done, taken = env.step(np.zeros(1))
            values.append(int(obs[0, 0, 0]))
            assert taken == 2  # action repeat: two env steps per agent step
        assert env.t == 6 and len(values) == 4  # the episode ends at --episode-length env steps
        assert len({v // 50 for v in values}) == 1  # one video per episode
        assert all((a % 50 + 2) % 40 == b % 50 for a, b in zip(values, values[1:]))  # one frame per env step
        starts.append(values[0])
    assert len({v // 50 for v in starts}) > 1 and len(set(starts)) == 6  # sampled anew per episode
    a, b = (R.DistractingDMC("cartpole-swingup", 3, videos, 2, 6) for _ in range(2))
    assert [int(a.reset()[0, 0, 0]) for _ in range(4)] == [int(b.reset()[0, 0, 0]) for _ in range(4)]  # seeded


def test_env_rng_state_restores_the_next_episode():
    videos = [np.full((5, 64, 64), v, np.uint8) for v in (30, 60, 90)]
    env = R.DistractingDMC("cartpole-swingup", 5, videos, 2, 1000)
    env.reset()
    state = env.rng_state()
    first = env.reset()
    env.set_rng_state(state)
    np.testing.assert_array_equal(env.reset(), first)  # same initial pose and background


def test_procedural_videos_deterministic_and_cached(tmp_path):
    a = D.procedural_videos(3, 12, 32, seed=4, data_dir=tmp_path / "a")
    b = D.procedural_videos(3, 12, 32, seed=4, data_dir=tmp_path / "b")
    c = D.procedural_videos(3, 12, 32, seed=5, data_dir=tmp_path / "a")
    assert len(a) == 3 and a[0].shape == (12, 32, 32) and a[0].dtype == np.uint8
    assert all((x == y).all() for x, y in zip(a, b)) and not (a[0] == c[0]).all()
    assert a[0].std() > 5 and np.abs(np.diff(a[0].astype(int), axis=0)).mean() > 0.5  # textured, and it moves
    (cache,) = (tmp_path / "b").glob("backgrounds-procedural-*.npz")
    cache.write_bytes(b"not a zip")  # a corrupt cache is rebuilt
    assert all((x == y).all() for x, y in zip(a, D.procedural_videos(3, 12, 32, seed=4, data_dir=tmp_path / "b")))
    train, evals = D.background_videos("procedural", None, 32, 8, 12, seed=4, data_dir=tmp_path / "a")
    assert len(train) == 6 and len(evals) == 2 and not any((t == e).all() for t in train for e in evals)


def test_video_folders(tmp_path):
    import cv2

    davis = tmp_path / "JPEGImages" / "480p"
    for name, v in (("blackswan", 50), ("bear", 100), ("boat", 150)):  # blackswan is a DAVIS 2017 val video
        (davis / name).mkdir(parents=True)
        for i in range(4):
            cv2.imwrite(str(davis / name / f"{i:05d}.jpg"), np.full((48, 80, 3), v + i, np.uint8))
    train, evals = D.background_videos("davis", davis, 64, num_frames=3)
    assert [v.shape for v in train + evals] == [(3, 64, 64)] * 3
    assert [int(v[0].mean()) for v in evals] == [50] and sorted(int(v[0].mean()) for v in train) == [100, 150]
    folder = tmp_path / "videos"
    folder.mkdir()
    out = cv2.VideoWriter(str(folder / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (40, 30))
    for i in range(6):
        out.write(np.full((30, 40, 3), 40 * i, np.uint8))
    out.release()
    (folder / "seq").mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / "seq" / f"{i}.png"), np.full((20, 20), 200, np.uint8))
    videos = D.video_folder(folder, 64)
    assert sorted(videos) == ["clip", "seq"] and videos["clip"].shape == (6, 64, 64) and videos["seq"].shape == (3, 64, 64)
    train, evals = D.background_videos("folder", folder, 64)
    assert len(train) == len(evals) == 1 and train[0] is not evals[0]  # disjoint
    with pytest.raises(FileNotFoundError, match="does not exist"):
        D.background_videos("folder", tmp_path / "nope", 64)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no videos; it should hold sub-folders of JPEG frames"):
        D.background_videos("davis", tmp_path / "empty", 64)


# ---- the algorithm ---------------------------------------------------------------------------------------------


def test_lambda_return_hand_case():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[10.0], [20.0], [30.0]])
    boot = torch.tensor([40.0])
    g, lam = 0.5, 0.5
    d = torch.full_like(r, g)
    r2 = 3 + g * 40  # R_2 = r_2 + g boot
    r1 = 2 + g * ((1 - lam) * 30 + lam * r2)
    r0 = 1 + g * ((1 - lam) * 20 + lam * r1)
    torch.testing.assert_close(R.lambda_return(r, v, d, boot, lam), torch.tensor([[r0], [r1], [r2]]))
    mc = R.lambda_return(r, v, d, boot, 1.0)  # lambda 1: the discounted Monte Carlo return
    assert mc[0].item() == pytest.approx(1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 40)


def test_balanced_kl_value_and_gradient_split():
    pm, ps = torch.zeros(4, 3, requires_grad=True), torch.ones(4, 3)
    qm, qs = torch.ones(4, 3, requires_grad=True), torch.ones(4, 3)
    kl = R.balanced_kl(pm, ps, qm, qs, 5 / 6)
    assert kl.item() == pytest.approx(3 * 0.5)  # KL(N(0,1) || N(1,1)) = 0.5 per dim, summed over 3
    kl.backward()
    # the prior gets 5/6 of the gradient, the posterior 1/6: d/dmu 0.5 (mu_post - mu_prior)^2 averaged over 4 rows
    torch.testing.assert_close(qm.grad, torch.full((4, 3), 5 / 6 * 1 / 4))
    torch.testing.assert_close(pm.grad, torch.full((4, 3), -1 / 6 * 1 / 4))


def test_dual_step_moves_the_multiplier_toward_the_constraint():
    for violation, direction in ((2.0, 1), (-2.0, -1)):
        log_lagrange = torch.tensor(math.log(1e-5), requires_grad=True)
        opt = torch.optim.Adam([log_lagrange], lr=1e-4)
        before = log_lagrange.item()
        R.dual_step(log_lagrange, opt, torch.tensor(violation))
        assert np.sign(log_lagrange.item() - before) == direction  # KL above target: lambda grows; below: shrinks


def test_plsm_path_present_or_absent():
    torch.manual_seed(0)
    b, s, a = torch.randn(5, 32), torch.randn(5, 8), torch.rand(5, 1)
    for plsm, sees_belief in ((True, False), (True, True), (False, False)):
        args = tiny_args(plsm=plsm, query_sees_belief=sees_belief, deter_size=32, stoch_size=8, hidden_size=32, query_dim=6)
        wm = R.WorldModel(args, 1)
        _, h = wm.rssm.belief_step(b, s, a)
        assert (h is not None) == plsm and (wm.rssm.query is not None) == plsm
        if plsm:
            assert h.shape == (5, 6) and wm.rssm.query[0].in_features == 8 + 1 + (32 if sees_belief else 0)
            assert wm.rssm.fc_input.in_features == 6 + 1  # the GRU input is built from (h, a), not (s, a)
        else:
            assert wm.rssm.fc_input.in_features == 8 + 1
        obs = torch.randint(0, 255, (4, 3, 3, 64, 64), dtype=torch.uint8)
        terms, stats, (bel, st) = R.model_losses(
            wm, torch.tensor(0.0), obs, torch.rand(4, 3, 1), torch.rand(4, 3), torch.zeros(4, 3), args
        )
        assert ("plsm_reg" in terms) == plsm and ("h_norm" in stats) == plsm and bel.shape == (9, 32) and st.shape == (9, 8)
        assert set(terms) >= {"reward_loss", "kl_loss"} and "probe_obs_loss" not in terms
        if plsm:
            assert terms["plsm_reg"].item() == pytest.approx(1e-7 * stats["h_norm"].item() ** 2, rel=0.5)
        losses = R.behaviour_losses(wm, R.Actor(40, 32, 1), R.mlp(40, 32, 3, 1), bel, st, args)
        assert all(torch.isfinite(v) for v in losses.values())


def test_probe_decoder_gets_no_gradient_into_the_model():
    args = tiny_args(probe_decoder=True, deter_size=16, stoch_size=4, hidden_size=16, query_dim=4)
    wm = R.WorldModel(args, 1)
    obs = torch.randint(0, 255, (3, 2, 3, 64, 64), dtype=torch.uint8)
    terms, _, _ = R.model_losses(wm, torch.tensor(0.0), obs, torch.rand(3, 2, 1), torch.rand(3, 2), torch.zeros(3, 2), args)
    terms["probe_obs_loss"].backward()
    assert all(p.grad is None for p in [*wm.encoder.parameters(), *wm.rssm.parameters(), *wm.reward.parameters()])
    assert all(p.grad is not None for p in wm.decoder.parameters())


# ---- bad input -------------------------------------------------------------------------------------------------

BAD_ARGS = [
    (dict(env="walker-fly"), "--env walker-fly is not a DMC task; did you mean walker-walk or walker-run"),
    (dict(env="lqr-lqr_2_1"), "--env lqr-lqr_2_1: lqr's actions are unbounded (+-1e10)"),  # reward overflow at 40 steps
    (dict(beta=-1.0), r"--beta must be a finite number in [0, inf), got -1.0"),
    (dict(beta=math.inf, skip_nonfinite=True), r"--beta must be a finite number in [0, inf), got inf"),  # ran to exit 0
    (dict(model_lr=math.nan), "--model-lr must be a finite number in (0, inf), got nan"),  # was Adam's traceback
    (dict(seed=-1), "--seed must be an integer in [0, 4294957295], got -1"),  # was numpy's traceback
    (dict(seed=2**32 - 10_000), "--seed must be an integer in [0, 4294957295]"),  # the eval env's seed adds 10000
    (dict(chunk_length=1), "--chunk-length must be an integer in [2, inf), got 1"),  # was a reshape traceback
    (dict(episode_length=1001), "--episode-length must be an integer in [1, 1000]"),  # DMC would end it at 1000
    (dict(horizon=2), "--horizon must be an integer in [3, inf), got 2"),
    (dict(batch_size=0), "--batch-size must be an integer in [1, inf), got 0"),
    (dict(batch_size=-3), "--batch-size must be an integer in [1, inf), got -3"),
    (dict(total_timesteps=0), "--total-timesteps must be an integer in [1, inf), got 0"),
    (dict(learning_starts=-1), "--learning-starts must be an integer in [0, inf), got -1"),
    (dict(checkpoint_freq=-5), "--checkpoint-freq must be an integer in [0, inf), got -5"),
    # the cross-field checks state the smallest valid value of the flag passed, not a derived quantity
    (
        dict(learning_starts=16),
        "--learning-starts must be at least 18 (more than --chunk-length 8 x --action-repeat 2 "
        "env steps, so a batch can be sampled), got 16",
    ),
    (dict(buffer_size=8), "--buffer-size must be at least 9 (more than --chunk-length 8), got 8"),
    (
        dict(background="procedural", eval_backgrounds="held-out", num_videos=1),  # evaluated on the training video
        "--eval-backgrounds held-out needs at least 2 videos, one held out: --num-videos must be at least 2, got 1",
    ),
    (dict(background="davis", background_dir="/nonexistent/davis"), "needs --background-dir pointing to a DAVIS 2017"),
    (dict(background="folder"), "--background folder needs --background-dir pointing to a folder of videos"),
    (dict(background="folder", background_dir=__file__), "pointing to a folder of videos, got " + __file__),  # a file
    (dict(background="davis", background_dir="/" + "x" * 300), "needs --background-dir pointing to a DAVIS"),  # too long
    # a missing --checkpoint file or a folder: read_checkpoint's line (test_every_bad_checkpoint_ends_in_one_line)
    (dict(eval_only=True), "--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt"),
    (dict(checkpoint="/x/model.pt"), "--checkpoint /x/model.pt is read only with --eval-only (to continue a run: --resume"),
    (
        dict(resume=True, run_dir="/nonexistent/run"),
        "--resume needs --run-dir holding a checkpoint.pt (none in /nonexistent/run)",
    ),
    (dict(resume=True, run_dir=__file__), f"--resume needs --run-dir holding a checkpoint.pt (none in {__file__})"),
]


@pytest.mark.parametrize("kw,message", BAD_ARGS)
def test_bad_arguments(kw, message):
    with pytest.raises(SystemExit) as err:
        R.check_args(tiny_args(**kw))
    text = str(err.value)
    assert text.startswith("repo_plsm.py: error: ") and message in text and "\n" not in text


def test_track_without_wandb(monkeypatch):
    """--track with wandb missing: one line saying what to install, from check_args, before the run dir exists (CI may
    have wandb installed, so it is hidden from find_spec)."""
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit) as err:
        R.check_args(tiny_args(track=True))
    assert str(err.value) == (
        "repo_plsm.py: error: --track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"
    )
    R.check_args(tiny_args())  # without --track wandb is never looked for


def test_memory_estimate_names_the_flag_to_lower():
    """Parameters + gradients + Adam (16 bytes each) and the replay buffer against the machine's memory, from networks
    built on the meta device: no RNG draw changes (the before / after tiny run in docs/repo_plsm.md shows the rest)."""
    rng = torch.get_rng_state()
    with pytest.raises(SystemExit) as err:
        R.check_memory(tiny_args(buffer_size=10**9), 1)  # 11.4 TiB of pixels: numpy's MemoryError before the check
    text = str(err.value)
    match = re.fullmatch(
        r"repo_plsm.py: error: this run needs \d+\.\d GiB before activations \(\d+\.\d\dM parameters with "
        r"their gradients and Adam state \d+\.\d GiB, --buffer-size 1000000000 \d+\.\d GiB\), more than "
        r"this machine's \d+\.\d GiB of memory: lower --buffer-size to at most (\d+)",
        text,
    )
    assert match, text
    R.check_memory(tiny_args(buffer_size=int(match[1])), 1)  # the value it names fits
    with pytest.raises(SystemExit, match=r"\(240\d+\.\d\dM parameters .* lower --deter-size, --hidden-size or --stoch-size$"):
        R.check_memory(tiny_args(deter_size=200_000, buffer_size=100), 1)  # the GRU's 6 x 200000^2 weights
    R.check_memory(tiny_args(buffer_size=1000), 6)
    assert torch.equal(torch.get_rng_state(), rng)


# ---- the file walk: every path the script reads or writes fails in one line ---------------------------------

OTHER_FILES = {  # the keys of each other script's model.pt / checkpoint.pt (their read_checkpoint calls)
    "tdmpc_plsm.py": ("args", "model", "plan_std", "global_step"),
    "tdmpc2_plsm.py": ("args", "model", "global_step"),
    "spr_plsm.py": ("args", "model", "num_actions", "global_step"),
    "cwm_plsm.py": ("args", "encoder", "transition", "obs_shape", "num_actions"),
}


def read_only_dir(tmp_path) -> Path:
    """A folder this process cannot write to: /sys for root (chmod does not stop root), else a chmod 500 folder."""
    if os.geteuid() == 0:
        return Path("/sys")
    (tmp_path / "ro").mkdir(mode=0o500)
    return tmp_path / "ro"


@pytest.fixture(scope="module")
def checkpoint_files(tmp_path_factory) -> dict:
    """name -> (path, the end of the one line read_checkpoint must stop with): broken files, this script's own older
    version, and the other four scripts' files, shaped as theirs (with and without their "script" key)."""
    d = tmp_path_factory.mktemp("checkpoints")
    (d / "corrupt.pt").write_bytes(b"garbage")
    (d / "empty.pt").write_bytes(b"")
    (d / "folder.pt").mkdir()
    torch.save([1, 2], d / "list.pt")
    torch.save({"something": 1}, d / "dict.pt")
    older = {k: 0 for k in R.STATE_KEYS} | {"args": {k: v for k, v in asdict(R.Args()).items() if k != "bf16"}}
    torch.save(older, d / "older.pt")  # an earlier repo_plsm.py's file: its args lack a flag
    before30 = {k: 0 for k in R.STATE_KEYS if k != "loop"} | {"script": "repo_plsm.py", "args": asdict(R.Args())}
    torch.save(before30, d / "before30.pt")  # a checkpoint.pt of the script before issue 30: no "loop" key
    version = "not a checkpoint of this version of repo_plsm.py (made by another script or an older version)"
    files = {
        "missing": (d / "missing.pt", "cannot read it (No such file or directory)"),
        "folder": (d / "folder.pt", "cannot read it (Is a directory)"),
        "corrupt": (d / "corrupt.pt", "corrupt, or not a checkpoint (UnpicklingError)"),
        "empty": (d / "empty.pt", "corrupt, or not a checkpoint (EOFError)"),
        "list": (d / "list.pt", version),
        "dict": (d / "dict.pt", version),
        "older": (d / "older.pt", version),
        "before30": (d / "before30.pt", version),
    }
    for script, keys in OTHER_FILES.items():
        state = {k: 0 for k in keys} | {"args": asdict(importlib.import_module(script[:-3]).Args())}
        torch.save({"script": script, **state}, d / f"{script}.pt")
        torch.save(state, d / f"{script}-unmarked.pt")  # made before the "script" key: caught by its args' names
        files[script] = (d / f"{script}.pt", f"made by {script}, not repo_plsm.py")
        files[f"{script}-unmarked"] = (d / f"{script}-unmarked.pt", version)
    return files


@pytest.mark.parametrize("flag,keys", [("--checkpoint", R.MODEL_KEYS), ("--resume", R.STATE_KEYS)])
def test_every_bad_checkpoint_ends_in_one_line(checkpoint_files, flag, keys, request):
    """model.pt / checkpoint.pt files that are missing, folders, corrupt, empty, not dicts, an older version's, or
    another script's: one line naming the flag, the path and the problem; and a real checkpoint of another script
    where conftest.py makes them (the session fixture other_checkpoints)."""
    cases = dict(checkpoint_files)
    try:
        others = request.getfixturevalue("other_checkpoints")
    except pytest.FixtureLookupError:
        others = {}
    for i, path in enumerate(others.values() if isinstance(others, dict) else others):
        cases[f"real-{i}"] = (Path(path), None)
    if flag == "--checkpoint":  # a pre-issue-30 checkpoint.pt still holds what --eval-only reads; only --resume refuses it
        assert R.read_checkpoint(cases.pop("before30")[0], flag, keys)["script"] == "repo_plsm.py"
    for name, (path, problem) in cases.items():
        with pytest.raises(SystemExit) as err:
            R.read_checkpoint(path, flag, keys)
        text = str(err.value)
        assert text.startswith(f"repo_plsm.py: error: {flag} {path}: ") and "\n" not in text, (name, text)
        if problem is None:  # a real file of another script
            assert re.search(r": (made by \w+\.py, not repo_plsm.py|not a checkpoint of this version)", text), text
        else:
            assert text.endswith(problem), (name, text)


def test_weights_that_do_not_fit_end_in_one_line(tmp_path):
    """A file with this script's keys and args whose tensors do not fit them: load_state_dict's traceback before."""
    args = tiny_args(deter_size=16, stoch_size=4, hidden_size=16, query_dim=4)
    nets = {"world_model": R.WorldModel(args, 1), "actor": R.Actor(20, 16, 1), "value": R.mlp(20, 16, 3, 1)}
    state = {k: net.state_dict() for k, net in nets.items()}
    state["actor"] = R.Actor(20, 16, 2).state_dict()  # two actions' head
    with pytest.raises(SystemExit, match=r"^repo_plsm.py: error: --checkpoint m.pt: its weights do not fit .*size mismatch"):
        R.load_weights(nets, state, "--checkpoint", "m.pt")


def test_run_dir_fails_in_one_line_and_leaves_nothing(tmp_path):
    (tmp_path / "file").write_text("")
    ro = read_only_dir(tmp_path)
    under_file, denied = "cannot write to it (Not a directory)", "cannot write to it ("  # (Permission denied), (Operation ...
    cases = [
        (tmp_path / "file", "cannot write to it (File exists)"),
        (tmp_path / "file" / "run", under_file),
        (ro, denied),
        (ro / "new" / "run", denied),
        (tmp_path / "made" / ("x" * 300) / "run", "cannot write to it (File name too long)"),  # "made" is removed again
    ]
    for run_dir, problem in cases:
        with pytest.raises(SystemExit) as err:
            R.make_run_dir(run_dir)
        assert str(err.value).startswith(f"repo_plsm.py: error: --run-dir {run_dir}: {problem}"), str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["file", *(["ro"] if ro.parent == tmp_path else [])])
    assert not (ro / "new").exists()
    R.make_run_dir(tmp_path / "a" / "b")  # a fresh nested one is made
    assert (tmp_path / "a" / "b").is_dir() and not list((tmp_path / "a" / "b").iterdir())


def test_background_and_cache_paths_fail_in_one_line(tmp_path, monkeypatch, capsys):
    """Errors raised inside datasets.py reach the user as one line naming the flag and path: a --background-dir with
    no videos or only unreadable ones, one this process may not read, a video cache that cannot be read. A cache that
    cannot be written (--data-dir under a file, or read-only) is no error: datasets.py warns and the run goes on."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "clip.mp4").write_bytes(b"not a video")
    (tmp_path / "file").write_text("")
    empty, broken = tmp_path / "empty", tmp_path / "broken"
    cases = [
        (empty, f"--background-dir {empty}: background directory {empty} holds no videos; it should hold video files"),
        (broken, f"--background-dir {broken}: background directory {broken}: none of its 1 videos could be read"),
    ]
    for folder, message in cases:
        with pytest.raises(SystemExit) as err:
            R.make_envs(tiny_args(background="folder", background_dir=str(folder)))
        assert str(err.value).startswith(f"repo_plsm.py: error: {message}") and "\n" not in str(err.value)
    for cache in (tmp_path / "file" / "c", read_only_dir(tmp_path) / "c"):
        env, eval_env, n_train, n_eval = R.make_envs(
            tiny_args(background="procedural", num_videos=2, video_frames=3, data_dir=str(cache))
        )
        assert (n_train, n_eval) == (1, 1) and f"warning: cannot write the dataset cache {cache}" in capsys.readouterr().err

    def denied(path, *a, **kw):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(D, "video_folder", denied)
    with pytest.raises(SystemExit, match=f"^repo_plsm.py: error: --background-dir {tmp_path}: Permission denied$"):
        R.make_envs(tiny_args(background="folder", background_dir=str(tmp_path)))
    monkeypatch.setattr(D, "procedural_videos", lambda *a: denied(a[-1]))  # (..., data_dir): e.g. an unreadable cache
    with pytest.raises(SystemExit, match=f"^repo_plsm.py: error: --data-dir {tmp_path}: Permission denied$"):
        R.make_envs(tiny_args(background="procedural", data_dir=str(tmp_path)))


def test_interrupted_writes_leave_no_temporary_file(tmp_path, monkeypatch):
    """The signal handler's SystemExit in the middle of an atomic write: the temporary file goes, the old file stays."""
    (tmp_path / "summary.json").write_text("old")

    def interrupted(src, dst):
        raise SystemExit(130)

    monkeypatch.setattr(R.os, "replace", interrupted)
    for write, name in ((R.write_json, "summary.json"), (R.save_checkpoint, "checkpoint.pt")):
        with pytest.raises(SystemExit):
            write(tmp_path / name, {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"] and (tmp_path / "summary.json").read_text() == "old"


def test_signal_line_names_the_checkpoint_and_the_command(tmp_path, monkeypatch, capsys):
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(sys, "argv", ["repo_plsm.py", "--env", "cartpole-swingup", "--resume"])
    try:
        R.stop_on_signals(tmp_path, False)
        with pytest.raises(SystemExit) as err:
            signal.raise_signal(signal.SIGTERM)
        assert err.value.code == 143 and capsys.readouterr().err == (
            "repo_plsm.py: interrupted by SIGTERM; no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot "
            "be resumed\n"
        )
        (tmp_path / "checkpoint.pt").write_bytes(b"")
        with pytest.raises(SystemExit) as err:
            signal.raise_signal(signal.SIGINT)
        assert err.value.code == 130 and capsys.readouterr().err == (
            f"repo_plsm.py: interrupted by SIGINT; resume from {tmp_path / 'checkpoint.pt'} with: python repo_plsm.py "
            f"--env cartpole-swingup --run-dir {tmp_path} --resume\n"
        )
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


@pytest.mark.slow
@pytest.mark.parametrize("case", ["corrupt-checkpoint", "unwritable-run-dir", "other-script-resume", "empty-background-dir"])
def test_bad_input_end_to_end(run_script, tmp_path, case):
    """From the shell: one line, a non-zero exit, no traceback, and no run dir left behind (the videos, envs and the
    memory check come before it is made)."""
    run_dir = tmp_path / "r"
    if case == "corrupt-checkpoint":
        (tmp_path / "model.pt").write_bytes(b"\x00" * 64)
        flags, message = (
            ["--eval-only", "--checkpoint", str(tmp_path / "model.pt")],
            f"--checkpoint {tmp_path / 'model.pt'}: corrupt",
        )
    elif case == "unwritable-run-dir":
        (tmp_path / "file").write_text("")
        run_dir = tmp_path / "file" / "run"
        flags, message = [*TINY, "--background", "none"], f"--run-dir {run_dir}: cannot write to it (Not a directory)"
    elif case == "other-script-resume":
        run_dir.mkdir()
        torch.save({"script": "spr_plsm.py", "args": {}}, run_dir / "checkpoint.pt")
        flags, message = [*TINY, "--resume"], f"--resume {run_dir / 'checkpoint.pt'}: made by spr_plsm.py, not repo_plsm.py"
    else:
        (tmp_path / "videos").mkdir()
        flags = [*TINY, "--background", "folder", "--background-dir", str(tmp_path / "videos")]
        message = f"--background-dir {tmp_path / 'videos'}: background directory {tmp_path / 'videos'} holds no videos"
    before = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else None
    proc = run_script("repo_plsm.py", *flags, "--run-dir", str(run_dir), check=False, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("repo_plsm.py: error:")]
    assert proc.returncode != 0 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"repo_plsm.py: error: {message}"), lines[0]
    assert (sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else None) == before  # nothing left behind


def test_non_finite_parameters_reach_the_losses_not_a_traceback():
    """torch's Normal raises a ValueError on a NaN mean (the traceback a diverged run used to end in); the script's
    losses let it through to the training phase's finiteness check and its one line, and first_nonfinite names the
    parameter that checks the weights."""
    args = tiny_args(deter_size=16, stoch_size=4, hidden_size=16, query_dim=4, horizon=3)
    wm, actor, value = R.WorldModel(args, 1), R.Actor(20, 16, 1), R.mlp(20, 16, 3, 1)
    assert R.first_nonfinite({"world_model": wm, "actor": actor, "value": value}) is None
    with torch.no_grad():
        wm.reward[0].weight[0, 0] = math.nan
    obs, zeros = torch.zeros(4, 2, 3, 64, 64, dtype=torch.uint8), torch.zeros(4, 2)
    terms, _, (belief, state) = R.model_losses(wm, torch.tensor(0.0), obs, zeros[..., None], zeros, zeros, args)
    finite = {k: bool(torch.isfinite(v)) for k, v in terms.items()}
    assert finite == {"reward_loss": False, "kl_loss": True, "plsm_reg": True}
    behaviour = R.behaviour_losses(wm, actor, value, belief, state, args)
    assert torch.isnan(behaviour["actor_loss"]) and torch.isnan(behaviour["value_loss"])
    assert R.first_nonfinite({"actor": actor, "world_model": wm, "value": value}) == "world_model.reward.0.weight"
    with torch.no_grad():
        actor.net[0].bias[0] = math.inf
    assert torch.isnan(actor.mode(torch.zeros(1, 20))).all()  # the mode's log-probs: no ValueError either


def test_a_non_finite_action_ends_in_one_line():
    """A policy with NaN weights acts NaN; MuJoCo raised a PhysicsError traceback (mjWARN_BADCTRL)."""
    env = R.DistractingDMC("cartpole-swingup", 0, [], 2, 40)
    env.reset()
    with pytest.raises(SystemExit, match=r"^repo_plsm.py: error: the policy's action is not finite \(\[nan\]\) at env step"):
        env.step(np.array([np.nan], np.float32))


# in range and finite, yet h^2 times 1e300 overflows float32: the world-model loss is infinite from the first step
DIVERGE = [*TINY, "--background", "none", "--total-timesteps", "120", "--beta", "1e300"]


@pytest.mark.slow
@pytest.mark.parametrize("skip", [False, True], ids=["stop", "skip-nonfinite"])
def test_divergence_ends_in_one_line(run_script, tmp_path, skip):
    """A loss that overflows stops the run at the end of its training phase with one line naming the non-finite
    terms, whichever op meets the NaN first (the NaN weights of the step after used to raise torch's Normal ValueError);
    with --skip-nonfinite every gradient step is skipped, and the end of the first phase stops the run (it exited 0)."""
    flags = [*DIVERGE, *(["--skip-nonfinite"] if skip else ["--train-steps", "1"]), "--run-dir", str(tmp_path / "r")]
    proc = run_script("repo_plsm.py", *flags, check=False, timeout=120)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    if skip:
        assert last == (
            "repo_plsm.py: error: non-finite losses in all 2 steps of the phase at update 2 (global_step=40); "
            "no checkpoint was written"
        )
    else:
        assert last.startswith("repo_plsm.py: error: non-finite plsm_reg, model_loss, ") and (
            last.endswith(" (a training phase's mean) at update 1 (global_step=40); no checkpoint was written")
        )
    assert not (tmp_path / "r" / "summary.json").exists()


# ---- smoke runs ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plsm_run(run_script, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("repo") / "plsm"
    flags = [*TINY, *CHECKPOINTS, "--capture-video", "--progress-interval", "0"]  # progress: every line
    proc = run_script("repo_plsm.py", *flags, "--run-dir", str(run_dir))
    (run_dir / "stdout.txt").write_text(proc.stdout)
    return run_dir


@pytest.mark.slow
def test_smoke_plsm(plsm_run):
    s = summary(plsm_run)
    assert s["script"] == "repo_plsm.py" and s["plsm"] is True and s["beta"] == 1e-7 and s["global_step"] == 240
    assert {"env", "seed", "wall_time_s", "sps", "args"} <= set(s) and s["sps"] > 0
    check_machine(s)
    assert len(s["eval_returns"]) == 1 and s["eval_return_mean"] == s["eval_returns"][0] and s["eval_return_std"] == 0
    assert [step for step, _ in s["eval_curve"]] == [120, 240] and 0 <= s["eval_return_mean"] <= 40
    assert s["background_key"] == "reference" and s["eval_backgrounds"] == "train" and s["eval_truncated"] == 0
    assert "3 train videos, eval on 3 train ones" in (plsm_run / "stdout.txt").read_text()  # --num-videos 4: 3 + 1 held out
    tb = scalars(plsm_run)
    for key in (
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "losses/reward_loss",
        "losses/kl_loss",
        "losses/kl_div",
        "losses/lagrange_multiplier",
        "losses/lagrange_loss",
        "losses/actor_loss",
        "losses/value_loss",
        "losses/action_entropy",
        "losses/plsm_reg",
        "stats/h_norm",
        "stats/z_norm",
        "eval/episodic_return",
    ):
        assert key in tb and all(math.isfinite(v) for v in tb[key]), key
    assert len(tb["losses/reward_loss"]) == 6  # training phases at 40, 80, ..., 240 env steps
    assert tb["charts/episodic_length"][0] == 40 and len(tb["charts/episodic_return"]) == 6
    assert (plsm_run / "checkpoint.pt").is_file() and sorted(p.name for p in (plsm_run / "videos").iterdir()) == [
        "eval_120.mp4",
        "eval_240.mp4",
    ]
    assert torch.load(plsm_run / "checkpoint.pt", weights_only=True)["script"] == "repo_plsm.py"
    assert not [p.name for p in plsm_run.rglob(".*")]  # no temporary file of an atomic write (videos included)


@pytest.mark.slow
def test_progress_lines_in_every_long_phase(plsm_run):
    """--progress-interval 0 prints every progress line: each agent step of acting (prefill marked, the whole run's
    ETA once a gradient step is timed), each gradient step of a training phase after the first, each eval step, and
    one line before each checkpoint write with the buffer; every phase's lines carry the run's ETA, none a nan."""
    out = (plsm_run / "stdout.txt").read_text().splitlines()
    assert not [line for line in out if "nan" in line]
    acting = [line for line in out if line.startswith("global_step=") and " SPS=" in line]
    assert [int(re.match(r"global_step=(\d+)", line)[1]) for line in acting] == list(range(2, 241, 2))  # 120 steps
    prefill = r"global_step=\d+ \(prefill ETA \d+:\d\d:\d\d\) episode=0 episodic_return=- SPS=\d+ run ETA \?"
    assert all(re.fullmatch(prefill, line) for line in acting[:19])  # no episode has ended: "-", not nan
    assert all(" (prefill" not in line and re.search(r" run ETA \d+:\d\d:\d\d$", line) for line in acting[20:])
    assert re.fullmatch(r"global_step=240 episode=6 episodic_return=\d+\.\d SPS=\d+ run ETA \d+:\d\d:\d\d", acting[-1])
    training = [line for line in out if line.startswith("  gradient step ")]  # --train-steps 2: one line per phase
    assert [line.split(" s/step")[0].rsplit(", ", 1)[0] for line in training] == [
        f"  gradient step 1/2 at global_step={step}" for step in range(40, 241, 40)
    ]
    assert all(re.search(r", \d+\.\d s/step, phase ETA \d+:\d\d:\d\d, run ETA \d+:\d\d:\d\d$", line) for line in training)
    evals = [line for line in out if line.startswith("  eval episode ")]
    assert [line.split(",")[1] for line in evals] == [f" env step {t}/40" for t in range(2, 41, 2)] * 2  # at 120, 240
    eval_progress = r"  eval episode 1/1, env step \d+/40, eval ETA \d+:\d\d:\d\d, run ETA \d+:\d\d:\d\d"
    assert all(re.fullmatch(eval_progress, line) for line in evals)
    writes = [line for line in out if line.startswith("writing ")]  # --checkpoint-freq 80: at 80 and 160 env steps
    assert [line.rsplit(", run ETA ", 1)[0] for line in writes] == [
        f"writing {plsm_run / 'checkpoint.pt'} with the replay buffer's {n} transitions ({n * 12288 / 2**30:.2f} GiB of "
        "observations)"
        for n in (40, 80)
    ]
    assert all(re.search(r", run ETA \d+:\d\d:\d\d$", line) for line in writes)
    results = [line for line in out if line.startswith("eval ")]
    assert [re.fullmatch(r"eval global_step=(\d+): return \d+\.\d \+- 0\.0 over 1 episodes", line)[1] for line in results] == [
        "120",
        "240",
    ]
    assert out[-1] == f"wrote {plsm_run / 'summary.json'}"


@pytest.mark.slow
def test_same_seed_same_numbers(plsm_run, run_script, tmp_path):
    """...and the progress lines change nothing: this run prints only every 10 s."""
    run_script("repo_plsm.py", *TINY, "--run-dir", str(tmp_path / "again"))  # no checkpoints: they draw no randomness
    a, b = summary(plsm_run), summary(tmp_path / "again")
    assert {k: a[k] for k in EVAL_KEYS} == {k: b[k] for k in EVAL_KEYS}


@pytest.mark.slow
def test_sigkill_then_resume_matches(plsm_run, tmp_path, data_dir):
    import os

    run_dir = tmp_path / "killed"
    env = {**os.environ, "PLSM_DATA_DIR": str(data_dir)}
    cmd = [sys.executable, str(ROOT / "repo_plsm.py"), *TINY, *CHECKPOINTS, "--run-dir", str(run_dir)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run_dir / "summary.json").exists(), "the run finished before it could be killed"
    step = torch.load(run_dir / "checkpoint.pt", weights_only=True)["global_step"]
    assert 80 <= step < 240
    out = subprocess.run([*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"resumed from {run_dir / 'checkpoint.pt'} at global_step={step}" in out.stdout
    a, b = summary(plsm_run), summary(run_dir)
    assert {k: a[k] for k in EVAL_KEYS} == {k: b[k] for k in EVAL_KEYS} and b["global_step"] == 240
    refused = subprocess.run([*cmd, "--resume", "--no-plsm"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "differ from the checkpoint's: --plsm True -> False" in refused.stderr
    assert "Traceback" not in refused.stderr


@pytest.mark.slow
def test_smoke_no_plsm_save_model_and_eval_only(run_script, tmp_path):
    run_dir = tmp_path / "repo"
    run_script("repo_plsm.py", *TINY, "--no-plsm", "--save-model", "--background", "none", "--run-dir", str(run_dir))
    s = summary(run_dir)
    assert s["plsm"] is False and (run_dir / "model.pt").is_file()
    tb = scalars(run_dir)
    assert "losses/reward_loss" in tb and "losses/plsm_reg" not in tb and "stats/h_norm" not in tb
    rssm = torch.load(run_dir / "model.pt", weights_only=True)["world_model"]
    assert not any(k.startswith("rssm.query") for k in rssm)
    eval_dir = tmp_path / "eval"
    flags = ["--env", "cartpole-swingup", "--background", "none", "--episode-length", "40", "--eval-episodes", "2"]
    out = run_script(
        "repo_plsm.py", "--eval-only", "--checkpoint", str(run_dir / "model.pt"), *flags, "--run-dir", str(eval_dir)
    ).stdout.splitlines()
    e = summary(eval_dir)
    assert e["plsm"] is False and e["global_step"] == 240 and len(e["eval_returns"]) == 2 and e["sps"] == 0.0
    assert all(0 <= r <= 40 for r in e["eval_returns"]) and e["eval_curve"] == [[240, e["eval_return_mean"]]]
    assert torch.load(run_dir / "model.pt", weights_only=True)["script"] == "repo_plsm.py"
    mean, std = e["eval_return_mean"], e["eval_return_std"]  # printed as training prints it, then the path
    assert out[-2:] == [
        f"eval global_step=240: return {mean:.1f} +- {std:.1f} over 2 episodes",
        f"wrote {eval_dir / 'summary.json'}",
    ]


@pytest.mark.slow
def test_eval_only_accepts_its_checkpoint_pt(plsm_run, run_script, tmp_path):
    """--eval-only --checkpoint takes a checkpoint.pt as well as a model.pt (the last one plsm_run wrote, at 160)."""
    flags = ["--background", "none", "--episode-length", "40", "--eval-episodes", "1", "--run-dir", str(tmp_path / "e")]
    out = run_script("repo_plsm.py", "--eval-only", "--checkpoint", str(plsm_run / "checkpoint.pt"), *flags).stdout
    e = summary(tmp_path / "e")
    assert e["global_step"] == 160 and e["plsm"] is True and e["args"]["deter_size"] == 32  # the shape from the file
    assert f"eval global_step=160: return {e['eval_return_mean']:.1f} +- 0.0 over 1 episodes\n" in out


def interrupt_after_checkpoint(cmd: list, run_dir, sig: int, env: dict, tmp_path) -> tuple[int, str]:
    """Start a run, send `sig` once its first checkpoint.pt exists, and return (exit status, stderr)."""
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 240
        while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(sig)
        code = proc.wait(timeout=120)
    assert not (run_dir / "summary.json").exists(), "the run finished before it could be interrupted"
    return code, (tmp_path / "stderr.txt").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_then_resume_matches(plsm_run, tmp_path, data_dir, sig):
    """Ctrl-C (SIGINT) or SIGTERM: exit status 130 / 143, one line naming the checkpoint and the command to resume
    with, no traceback, no temporary file; the printed command (SIGINT's) then ends with the eval numbers and losses
    of the uninterrupted run."""
    run_dir = tmp_path / "run"
    env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir)}
    cmd = [sys.executable, str(ROOT / "repo_plsm.py"), *TINY, *CHECKPOINTS, "--run-dir", str(run_dir)]
    code, stderr = interrupt_after_checkpoint(cmd, run_dir, sig, env, tmp_path)
    command = shlex.join(["python", cmd[1], *cmd[2:], "--resume"])
    name = signal.Signals(sig).name
    assert code == 128 + sig and "Traceback" not in stderr, stderr
    assert stderr.splitlines() == [
        f"repo_plsm.py: interrupted by {name}; resume from {run_dir / 'checkpoint.pt'} with: {command}"
    ]
    assert not [p.name for p in run_dir.rglob(".*")]  # nothing half-written
    if sig != signal.SIGINT:
        return
    resume = shlex.split(stderr.split(" with: ", 1)[1])
    out = subprocess.run([sys.executable, *resume[1:]], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    a, b = summary(plsm_run), summary(run_dir)
    assert {k: a[k] for k in EVAL_KEYS} == {k: b[k] for k in EVAL_KEYS} and b["global_step"] == 240
    losses_a, losses_b = (
        {k: v for k, v in scalars(d).items() if k.startswith(("losses/", "stats/"))} for d in (plsm_run, run_dir)
    )
    assert losses_a == losses_b and len(losses_b["losses/reward_loss"]) == 6


def test_tanh_normal_entropy_matches_the_sample_estimate():
    torch.manual_seed(0)
    mean, std = torch.randn(50, 3), torch.rand(50, 3) + 0.1
    torch.manual_seed(1)
    fast = R.tanh_normal_entropy(mean, std, samples=100)
    torch.manual_seed(1)
    x = mean + std * torch.randn(100, 50, 3)
    direct = -R.tanh_normal_log_prob(x, mean, std).mean()  # RePo's -mean log pi over the same samples
    torch.testing.assert_close(fast, direct, rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # bfloat16 on a CPU: tens of seconds on a shared 2-core machine
def test_bf16_keeps_the_loss_and_fp32_state():
    """--bf16 autocasts the matmuls and convolutions only: the total loss on a fixed batch moves by < 1%, every term
    is fp32, and after an update the master weights, their gradients and Adam's state stay fp32."""
    args = tiny_args(deter_size=32, stoch_size=8, hidden_size=32, query_dim=8, horizon=5, probe_decoder=True)
    torch.manual_seed(0)
    wm, actor, value = R.WorldModel(args, 1), R.Actor(40, 32, 1), R.mlp(40, 32, 3, 1)
    obs = torch.randint(0, 255, (8, 6, 3, 64, 64), dtype=torch.uint8)
    batch = (obs, torch.rand(8, 6, 1) * 2 - 1, torch.rand(8, 6), torch.zeros(8, 6))
    log_lagrange = torch.tensor(math.log(1e-5), requires_grad=True)
    cpu, totals = torch.device("cpu"), {}
    for bf16 in (False, True):
        run_args = R.Args(**{**vars(args), "bf16": bf16})
        torch.manual_seed(1)  # the same noise draws: the states, imagination and entropy samples are fp32 either way
        with R.autocast(run_args, cpu):
            terms, stats, (belief, state) = R.model_losses(wm, log_lagrange, *batch, run_args)
            behaviour = R.behaviour_losses(wm, actor, value, belief, state, run_args)
        out = [*terms.values(), *behaviour.values(), *stats.values(), belief, state]
        assert all(t.dtype == torch.float32 for t in out), [t.dtype for t in out]
        totals[bf16] = sum(terms.values()) + behaviour["actor_loss"] + behaviour["value_loss"]
    assert abs(totals[True] / totals[False] - 1) < 0.01, (totals[True].item(), totals[False].item())
    assert totals[True] != totals[False]  # the matmuls did run in bfloat16
    model_opt, actor_opt = torch.optim.Adam(wm.parameters()), torch.optim.Adam(actor.parameters())
    R.optimize(model_opt, sum(terms.values()), wm.parameters(), 100.0)  # the bf16 pass's graph
    R.optimize(actor_opt, behaviour["actor_loss"], list(actor.parameters()), 100.0, inputs=list(actor.parameters()))
    for net, opt in ((wm, model_opt), (actor, actor_opt)):
        assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in net.parameters())
        assert opt.state and all(v.dtype == torch.float32 for st in opt.state.values() for k, v in st.items() if k != "step")
    latent = R.act(wm, actor, R.initial_latent(run_args, 1, cpu), obs[0, 0].numpy(), run_args, cpu, explore=False)
    assert all(t.dtype == torch.float32 for t in latent)


def test_docs_show_every_plsm_line():
    """docs/repo_plsm.md's "Every `# PLSM:` line" block is what grep prints, and every marker says what it marks."""
    lines = [line for line in (ROOT / "repo_plsm.py").read_text().splitlines() if "# PLSM:" in line]
    assert len(lines) >= 17 and all(line.split("# PLSM:", 1)[1].strip() for line in lines)
    docs = (ROOT / "docs" / "repo_plsm.md").read_text()
    block = docs.split("### Every `# PLSM:` line", 1)[1].split("```text\n", 1)[1].split("\n```", 1)[0]
    assert block.splitlines() == lines
