import copy
import importlib.util
import json
import os
import random
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import ROOT, check_machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import tdmpc2_plsm as T

# 200 decisions: 50 random, 50 pretraining updates, 150 planned with one update each; about 10 s on one core
TINY = ["--env", "cartpole-swingup", "--total-timesteps", "400", "--learning-starts", "100", "--episode-length", "100",
        "--eval-freq", "200", "--eval-episodes", "1", "--batch-size", "16", "--num-samples", "32", "--num-elites", "8",
        "--num-pi-trajs", "4", "--iterations", "2", "--mlp-dim", "32", "--enc-dim", "16", "--latent-dim", "16"]  # fmt: skip


def tiny_args(**kw) -> T.Args:
    args = T.Args(
        env="cartpole-swingup",
        batch_size=8,
        num_samples=32,
        num_elites=8,
        num_pi_trajs=4,
        iterations=2,
        mlp_dim=32,
        enc_dim=16,
        latent_dim=16,
        episode_length=100,
        learning_starts=100,
    )
    return T.resolve_defaults(replace(args, **kw))


def filled_buffer(ep_len=10, episodes=3, capacity=4, horizon=3) -> T.ReplayBuffer:
    """Episode e holds obs t + 100 e (t = 0..L), action and reward t + 100 e, so a window's provenance is readable."""
    buf = T.ReplayBuffer(capacity, ep_len, 5, 1, horizon, "cpu")
    for e in range(episodes):
        steps = torch.arange(ep_len + 1, dtype=torch.float32) + 100 * e
        buf.add(steps[:, None].repeat(1, 5), steps[:-1, None], steps[:-1])
    return buf


def on_simplices(z: torch.Tensor, group: int = 8) -> bool:
    g = z.unflatten(-1, (-1, group))
    return bool((g >= 0).all() and torch.allclose(g.sum(-1), torch.ones(())))


def test_model_sizes_and_shapes():
    assert [T.resolve_defaults(T.Args(model_size=s)).latent_dim for s in (1, 5, 19, 48, 317)] == [128, 512, 768, 768, 1376]
    one, five = T.resolve_defaults(T.Args(model_size=1)), T.resolve_defaults(T.Args())
    assert (one.mlp_dim, one.enc_dim, one.num_q) == (384, 256, 2)
    assert (five.mlp_dim, five.num_q, five.batch_size) == (512, 5, 256)
    big = T.WorldModel(6, 1, replace(five, plsm=False, iterations=6))  # the 5M model (acrobot's 6 obs, 1 action)
    assert 4.8e6 < sum(p.numel() for n, p in big.named_parameters() if not n.startswith("_target")) < 5.0e6
    for plsm in (True, False):
        args = tiny_args(plsm=plsm)
        torch.manual_seed(0)
        model = T.WorldModel(5, 2, args)
        z = model.encode(torch.randn(7, 5))
        assert z.shape == (7, 16) and on_simplices(z)
        z2, h = model.next(z, torch.rand(7, 2) * 2 - 1)
        assert z2.shape == (7, 16) and on_simplices(z2) and (h is not None) == plsm and hasattr(model, "_query") == plsm
        if plsm:  # z' = SimNorm(z + d(h, a)), with |h| = |z|
            a = torch.rand(7, 2)
            z2, h = model.next(z, a)
            assert h.shape == z.shape
            torch.testing.assert_close(z2, T.simnorm(z + model._dynamics(torch.cat([h, a], -1)), 8))
            with torch.no_grad():
                model._dynamics[-1].weight.zero_()
                model._dynamics[-1].bias.zero_()  # d(h, a) = 0: "log-z" keeps z, "z" does not (softmax(z) != z)
            assert not torch.allclose(model.next(z, a)[0], z, atol=1e-3)
            model.args = replace(args, plsm_residual="log-z")
            torch.testing.assert_close(model.next(z, a)[0], z)
        assert model.reward(z, torch.zeros(7, 2)).shape == (7, 101)
        assert (model.reward(z, torch.zeros(7, 2)) == model._reward[-1].bias).all()  # last layer zeroed (tdmpc2)
        action, mean, entropy = model.pi(z)
        assert action.shape == mean.shape == (7, 2) and entropy.shape == (7, 1) and (action.abs() <= 1).all()
        assert model.Q(z, action, "all").shape == (5, 7, 101) and model.Q(z, action).shape == (7, 1)
        q = model.Q(z, action)  # the Qs' last layer is zeroed: every value starts at symexp(0) = 0
        torch.testing.assert_close(q, torch.zeros(7, 1), atol=1e-5, rtol=0)
        act, plan_mean, stats = T.plan(model, torch.randn(5), None, args, eval_mode=False)
        assert act.shape == (2,) and plan_mean.shape == (3, 2) and (act.abs() <= 1).all()
        act, _, _ = T.plan(model, torch.randn(5), plan_mean, args, eval_mode=True)  # warm start
        assert torch.isfinite(act).all() and set(stats) == {"plan_elite_value", "plan_std"}


def test_two_hot_round_trip_and_symlog_inverse():
    args = T.Args()
    x = torch.tensor([[-500.0], [-3.3], [-0.01], [0.0], [0.7], [12.0], [900.0]])
    torch.testing.assert_close(T.symexp(T.symlog(x)), x)
    torch.testing.assert_close(T.symlog(torch.tensor([np.e - 1])), torch.tensor([1.0]))
    target = T.two_hot(x, args)
    assert target.shape == (7, 101) and torch.allclose(target.sum(1), torch.ones(7))
    assert ((target > 0).sum(1) <= 2).all()  # at most two neighbouring bins
    bins = torch.linspace(-10, 10, 101)
    torch.testing.assert_close((target * bins).sum(1, keepdim=True), T.symlog(x))  # the bins' mean is symlog(x)
    torch.testing.assert_close(T.two_hot_inv(torch.log(target + 1e-30), args), x, rtol=1e-4, atol=1e-4)
    beyond = T.two_hot(torch.tensor([[1e6], [-1e6]]), args)  # symlog(1e6) = 13.8 > vmax: clamped to the end bins
    assert beyond[0, -1] == 1 and beyond[1, 0] == 1
    ce = T.soft_ce(torch.log(target + 1e-30), x, args)  # the cross-entropy is the target's entropy at its own logits
    assert ce.shape == (7, 1) and (ce >= -1e-5).all() and (ce <= np.log(2) + 1e-5).all()


def test_discount_heuristic():
    discount = lambda decisions: T.resolve_defaults(T.Args(episode_length=2 * decisions)).discount  # action repeat 2
    assert discount(500) == pytest.approx(0.99) and T.resolve_defaults(T.Args()).discount == discount(500)  # DMC's 1000
    assert discount(100) == 0.95 and discount(10_000) == 0.995  # the clip bounds
    assert T.resolve_defaults(T.Args(episode_length=400)).discount == pytest.approx(0.975)  # 200 decisions
    assert T.resolve_defaults(T.Args(discount=0.9)).discount == 0.9
    assert T.resolve_defaults(T.Args()).learning_starts == 5000  # max(1000, 5 x 500) decisions x action repeat 2
    assert T.resolve_defaults(T.Args()).beta == 0.1 and T.resolve_defaults(T.Args(env="humanoid-walk")).beta == 1e-3


def constant_q_model(args) -> T.WorldModel:
    """A model whose Q member k (online and target) outputs the value k + 1 for every input."""
    model = T.WorldModel(5, 1, args)
    with torch.no_grad():
        for net in (model._Qs, model._target_Qs):
            net.w[2].zero_()
            net.b[2].copy_(torch.log(T.two_hot(torch.arange(1.0, 6.0)[:, None], args) + 1e-30)[:, None, :])
    return model


def test_min_and_avg_of_two_random_qs():
    args = tiny_args()
    model = constant_q_model(args)
    z, a = model.encode(torch.randn(4, 5)), torch.zeros(4, 1)
    values = T.two_hot_inv(model.Q(z, a, "all"), args)[..., 0]
    torch.testing.assert_close(values, torch.arange(1.0, 6.0)[:, None].expand(5, 4), rtol=1e-4, atol=1e-4)
    torch.manual_seed(0)
    mins = [round(model.Q(z, a, "min")[0, 0].item(), 3) for _ in range(2000)]
    avgs = {round(model.Q(z, a, "avg", target=True)[0, 0].item(), 3) for _ in range(300)}
    counts = {v: mins.count(v) / len(mins) for v in set(mins)}
    assert set(counts) == {1.0, 2.0, 3.0, 4.0}  # never 5: two distinct members, the smaller of the pair
    for v, p in zip((1.0, 2.0, 3.0, 4.0), (0.4, 0.3, 0.2, 0.1)):  # P(min = k) = (5 - k) / 10
        assert abs(counts[v] - p) < 0.04, counts
    assert avgs == {(i + j) / 2 for i in range(1, 6) for j in range(i + 1, 6)}
    buf = filled_buffer()
    torch.manual_seed(1)
    obs, action, reward = buf.sample(64)
    *_, terms = T.model_loss(model, (obs / 100, action.clamp(-1, 1), reward / 100), args)
    bootstrap = ((terms["td_target"] - reward / 100) / args.discount).round(decimals=3)
    assert set(bootstrap.unique().tolist()) <= {1.0, 2.0, 3.0, 4.0}  # the TD target: min of 2 random target Qs


def test_mish_matches_torchs():
    """The one-exp Mish against F.mish and float64, values and gradients, from deep negatives to past the clamp"""
    x = torch.cat([torch.linspace(-100, 100, 20001), torch.tensor([-1e4, -88.0, 19.99, 20.0, 20.01, 1e4])])
    x64 = x.double().requires_grad_()
    ref = F.mish(x64)
    (ref_grad,) = torch.autograd.grad(ref.sum(), x64)
    x32 = x.clone().requires_grad_()
    y = T.Mish.apply(x32)
    (grad,) = torch.autograd.grad(y.sum(), x32)
    assert y.dtype == grad.dtype == torch.float32 and torch.isfinite(y).all() and torch.isfinite(grad).all()
    torch.testing.assert_close(y.double(), ref.detach(), rtol=5e-7, atol=1e-30)  # 2.2e-7 seen
    torch.testing.assert_close(grad.double(), ref_grad, rtol=0, atol=2e-6)
    torch.testing.assert_close(y, F.mish(x), rtol=5e-7, atol=1e-30)
    assert torch.autograd.gradcheck(T.Mish.apply, (torch.randn(64, dtype=torch.float64, requires_grad=True) * 5,))


def test_simnorm_and_the_policy():
    x = torch.randn(3, 24) * 5
    s = T.simnorm(x, 8)
    assert on_simplices(s) and torch.allclose(s[:, :8], torch.softmax(x[:, :8], -1))
    args = tiny_args()
    torch.manual_seed(0)
    model = T.WorldModel(5, 3, args)
    with torch.no_grad():
        model._pi[-1].bias[3:] = -50.0  # log_std's pre-activation far below: tanh -> -1, log_std -> log_std_min
    z = model.encode(torch.randn(2000, 5))
    torch.manual_seed(1)
    action, mean, entropy = model.pi(z)
    assert (action.abs() <= 1).all() and torch.allclose(mean, torch.tanh(model._pi(z)[:, :3]))
    torch.manual_seed(1)
    eps = torch.randn(2000, 3)
    log_std = torch.full((2000, 3), -10.0)
    expected_action = torch.tanh(model._pi(z)[:, :3] + eps * log_std.exp())
    torch.testing.assert_close(action, expected_action)
    # tdmpc2's scaled entropy: -(squashed log prob) x (pre-squash log prob x A) / (squashed log prob), i.e. the
    # Gaussian's -log prob x action dims
    pre = (-0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1, keepdim=True)
    torch.testing.assert_close(entropy, -3 * pre, rtol=1e-4, atol=1e-3)


def test_replay_windows_are_uniform_and_inside_episodes():
    buf = filled_buffer(episodes=5, capacity=3)  # 5 episodes into 3 slots: episodes 0 and 1 were overwritten
    torch.manual_seed(0)
    obs, action, reward = buf.sample(6000)
    assert obs.shape == (4, 6000, 5) and action.shape == (3, 6000, 1) and reward.shape == (3, 6000, 1)
    start = obs[0, :, 0]
    episode, t = start // 100, start % 100
    assert set(episode.tolist()) == {2.0, 3.0, 4.0} and set(t.tolist()) == set(range(8))  # starts 0..L-H
    torch.testing.assert_close(obs[..., 0], start + torch.arange(4.0)[:, None])  # never crosses an episode's end
    torch.testing.assert_close(action[..., 0], start + torch.arange(3.0)[:, None])  # a_t is taken at obs_t
    torch.testing.assert_close(reward[..., 0], start + torch.arange(3.0)[:, None])
    counts = torch.bincount((episode * 8 + t - 16).long(), minlength=24).float()
    assert counts.min() > 180 and counts.max() < 320  # uniform: 250 each


def test_running_scale_and_losses():
    scale = T.RunningScale(0.01)
    scale.update(torch.linspace(0, 100, 101)[:, None])  # 95th - 5th percentile = 90
    torch.testing.assert_close(scale.value, torch.tensor([1 + 0.01 * 89]))
    scale.update(torch.zeros(10, 1))  # a range below 1 counts as 1
    torch.testing.assert_close(scale.value, torch.tensor([1.89 * 0.99 + 0.01]))
    for plsm in (True, False):
        args = tiny_args(plsm=plsm, beta=0.5)
        torch.manual_seed(0)
        model = T.WorldModel(5, 1, args)
        batch = filled_buffer().sample(8)
        batch = (batch[0] / 100, batch[1].clamp(-1, 1), batch[2] / 100)
        torch.manual_seed(4)
        total, stats, zs, terms = T.model_loss(model, batch, args)
        assert zs.shape == (4, 8, 16) and torch.isfinite(total) and ("plsm_reg" in stats) == plsm == ("h_norm" in stats)
        torch.manual_seed(4)
        without, *_ = T.model_loss(model, batch, replace(args, beta=0.0))
        z, cons, reg = model.encode(batch[0][0]), 0.0, 0.0
        for t in range(3):
            z, h = model.next(z, batch[1][t])
            cons = cons + 0.5**t * (z - model.encode(batch[0][t + 1])).pow(2).mean()
            reg = reg + (0.5**t * h.pow(2).sum(-1).mean() if plsm else 0.0)
        torch.testing.assert_close(terms["consistency_loss"], cons / 3)  # tdmpc2: sum_t rho^t mse / H
        torch.testing.assert_close(total - without, 0.5 * torch.as_tensor(reg) / 3)  # PLSM: the same reduction, beta x


def test_update_changes_the_model_and_skips_nonfinite(tmp_path):
    args = tiny_args(skip_nonfinite=True)
    torch.manual_seed(0)
    model, scale = T.WorldModel(5, 1, args), T.RunningScale(args.tau)
    optim, pi_optim = T.make_optimizers(model, args)
    assert optim.param_groups[0]["lr"] == pytest.approx(3e-4 * 0.3) and pi_optim.defaults["eps"] == 1e-5
    buf = filled_buffer()
    buf.obs /= 100
    target_before = copy.deepcopy(model._target_Qs.state_dict())
    stats = T.update(model, optim, pi_optim, scale, buf, args)
    assert all(torch.isfinite(v).all() for v in stats.values())
    for k, v in model._target_Qs.state_dict().items():  # lerp by tau towards the updated online Qs
        torch.testing.assert_close(v, target_before[k] + 0.01 * (model._Qs.state_dict()[k] - target_before[k]))
    buf.reward[:] = float("nan")
    before = [p.clone() for p in model.parameters()]
    assert T.update(model, optim, pi_optim, scale, buf, args) is None
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    bad = T.update(model, optim, pi_optim, scale, buf, replace(args, skip_nonfinite=False))
    message = r"non-finite (reward_loss|value_loss) at update 3 \(global_step=400\); no checkpoint was written$"
    with pytest.raises(SystemExit, match=message):
        T.episode_means([stats, stats, stats, bad], 4, 400, tmp_path)
    (tmp_path / "checkpoint.pt").touch()
    with pytest.raises(SystemExit, match=r"at update 3 \(global_step=400\); checkpoint.pt holds the last good state$"):
        T.episode_means([stats, stats, stats, bad], 4, 400, tmp_path)
    fresh = T.WorldModel(5, 1, args)  # the first non-finite parameter, by name, stops a checkpoint from being written
    assert T.first_nonfinite({"model": fresh}) is None
    with torch.no_grad():
        fresh._reward[0].weight[0, 0] = float("inf")
    assert T.first_nonfinite({"model": fresh}) == "model._reward.0.weight"


@pytest.mark.slow
def test_compiled_q_matches_eager_with_two_qs():
    """--compile with --num-q 2, where the 2 random Qs are the whole ensemble: indexing them by a randperm crashed
    inductor (torch 2.13), so they are used as they are. The compiled mean of the pair equals eager's. (Only
    the Q is compiled here: compiling the whole value estimate or loss costs 40 s to minutes on this CI's CPU.)"""
    args = tiny_args(num_q=2)
    torch.manual_seed(0)
    model = T.WorldModel(5, 1, args)
    for w in model._Qs.w:  # tdmpc2 zeroes the last layer: give it weights, so that the two Qs differ
        torch.nn.init.normal_(w)
    z, a = T.simnorm(torch.randn(16, 16), 8), torch.rand(16, 1) * 2 - 1
    eager = model.Q(z, a, "avg")
    assert eager.shape == (16, 1) and not torch.equal(eager, model.Q(z, a, "min"))
    both = T.two_hot_inv(model.Q(z, a, "all"), args)  # (2, 16, 1): the pair is the whole ensemble
    torch.testing.assert_close(eager, both.mean(0))
    torch.testing.assert_close(model.Q(z, a, "min"), both.min(0).values)
    torch.testing.assert_close(torch.compile(model.Q)(z, a, "avg"), eager, rtol=1e-4, atol=1e-5)


def test_bf16_keeps_the_loss_and_fp32_state():
    args = tiny_args(mlp_dim=64)
    torch.manual_seed(0)
    model = T.WorldModel(5, 1, args)
    buf = filled_buffer()
    buf.obs /= 100
    torch.manual_seed(3)
    batch = buf.sample(16)
    losses = {}
    for bf16 in (False, True):
        torch.manual_seed(4)
        with T.autocast(replace(args, bf16=bf16), torch.device("cpu")):
            total, stats, zs, terms = T.model_loss(model, batch, replace(args, bf16=bf16))
        assert all(t.dtype == torch.float32 for t in (total, zs, *terms.values()))
        losses[bf16] = total
    assert abs(losses[True] / losses[False] - 1) < 0.01 and losses[True] != losses[False]  # 1.1e-4 seen
    bf_args = replace(args, bf16=True)
    optim, pi_optim = T.make_optimizers(model, bf_args)
    stats = T.update(model, optim, pi_optim, T.RunningScale(0.01), buf, bf_args)
    assert torch.isfinite(stats["total_loss"]) and stats["total_loss"].dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in model.parameters())
    action, mean, plan_stats = T.plan(model, torch.randn(5), None, bf_args, False)
    assert action.dtype == mean.dtype == plan_stats["plan_elite_value"].dtype == torch.float32


BAD_ARGS = [
    ({"beta": -0.1}, r"--beta must be a finite number in \[0, inf\), got -0.1"),
    ({"batch_size": 0}, r"--batch-size must be an integer in \[1, inf\), got 0"),
    ({"learning_rate": float("nan")}, r"--learning-rate must be a finite number in \(0, inf\), got nan"),
    ({"model_size": 7}, "--model-size must be one of 1, 5, 19, 48, 317, got 7"),
    ({"latent_dim": 100}, r"--latent-dim 100 must be a multiple of --simnorm-dim 8 \(e.g. 96 or 104\)$"),
    ({"learning_starts": 500}, "--learning-starts 500 must cover one episode: at least --episode-length 1000 "),
    ({"episode_length": 999}, r"must be a multiple of --action-repeat 2 and longer than --horizon 3 decisions \(at least 8\)"),
    ({"buffer_size": 10}, "--buffer-size 10 must hold one episode: at least --episode-length 1000$"),
    ({"total_timesteps": 1}, r"--total-timesteps 1 must be at least 5001, above --learning-starts 5000 \(the random "),
    ({"num_pi_trajs": 512}, r"--num-pi-trajs 512 must be below --num-samples 512 \(at most 511\)$"),
    ({"num_elites": 600}, "--num-elites 600 must be at most --num-samples 512$"),
    ({"vmin": 10.0}, "--vmin 10.0 must be below --vmax 10.0$"),
    ({"min_std": 3.0}, "--min-std 3.0 must be at most --max-std 2.0$"),
    ({"env": "lqr-lqr_2_1"}, "lqr's actions are unbounded"),
    ({"eval_only": True}, "--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt$"),
    ({"resume": True, "run_dir": "/nonexistent/run"}, r"--resume needs --run-dir holding a checkpoint.pt"),
]


@pytest.mark.parametrize("changes,message", BAD_ARGS)
def test_bad_arguments_give_one_clear_line(changes, message):
    with pytest.raises(SystemExit, match=message) as err:
        T.check_args(T.resolve_defaults(T.Args(**changes)))
    assert str(err.value).startswith("tdmpc2_plsm.py: error: ") and "\n" not in str(err.value)


def test_env_names_suggest_the_closest():
    assert T.parse_env("cup-catch") == ("ball_in_cup", "catch") and T.parse_env("finger-turn-hard") == ("finger", "turn_hard")
    for typo, close in [("acrobot-swing", "acrobot-swingup"), ("walker_walk", "walker-walk"), ("Cheetah-Run", "cheetah-run")]:
        with pytest.raises(SystemExit) as err:
            T.parse_env(typo)
        message = str(err.value)  # up to 3 names, the closest first
        assert message.startswith(f"tdmpc2_plsm.py: error: --env {typo} is not a DeepMind Control task; did you mean {close}")
        assert message.endswith("? (every task: dm_control.suite.ALL_TASKS as DOMAIN-TASK)") and message.count(" or ") <= 2
    with pytest.raises(SystemExit, match=r"--env zzz is not a DeepMind Control task \(every task: "):
        T.parse_env("zzz")  # nothing close: no guess, and no list of every task either


def test_track_without_wandb_says_what_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit) as err:
        T.check_args(T.resolve_defaults(T.Args(track=True)))
    assert str(err.value) == (
        "tdmpc2_plsm.py: error: --track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"
    )


def test_memory_and_time_estimates_draw_no_random_number(monkeypatch, capsys):
    """check_memory builds the model on the meta device: no random draw, no memory. It stops where the model, Adam and
    the buffer exceed the machine's memory, naming the larger part's flag, and on a CPU warns where 10k env steps
    project to more than an hour (here at a fixed 65 GFLOP/s: half of 130, a 2-core AMD EPYC's fp32 matmul peak)."""
    states = torch.get_rng_state(), random.getstate(), np.random.get_state()[1].copy()
    monkeypatch.setattr(T.timeit, "repeat", lambda *a, **kw: [512**3 / 65e9])
    cpu = torch.device("cpu")
    T.check_memory(tiny_args(), 5, 1, cpu)
    T.check_memory(T.resolve_defaults(T.Args(model_size=1, iterations=6)), 6, 1, cpu)  # 0.6 h: no warning
    assert capsys.readouterr().out == ""
    T.check_memory(T.resolve_defaults(T.Args(iterations=6)), 6, 1, cpu)  # the default, 5M model: 1.9 h
    T.check_memory(T.resolve_defaults(T.Args(model_size=317, iterations=6)), 6, 1, cpu)  # the 341M model
    out = capsys.readouterr().out.splitlines()
    assert out[0] == (
        "warning: 10k env steps will take about 1.9 h on this CPU (87 GFLOP of matmuls per decision at 65 "
        "GFLOP/s, half its measured fp32 matmul rate); a GPU, or a smaller --model-size, --num-samples or "
        "--batch-size, is faster"
    )
    assert out[1].startswith("warning: 10k env steps will take about 81.0 h on this CPU (3789 GFLOP ") and len(out) == 2
    assert torch.equal(states[0], torch.get_rng_state()) and states[1] == random.getstate()
    assert (states[2] == np.random.get_state()[1]).all()
    monkeypatch.setattr(os, "sysconf", lambda name: {"SC_PAGE_SIZE": 4096, "SC_PHYS_PAGES": 2**20}[name])  # 4 GiB
    with pytest.raises(SystemExit) as err:  # 341M parameters x 4 (with gradients and Adam) + 183M target Qs, fp32
        T.check_memory(T.resolve_defaults(T.Args(model_size=317, iterations=6)), 6, 1, cpu)
    assert str(err.value) == (
        "tdmpc2_plsm.py: error: the model, its Adam state and the replay buffer need 5.8 GiB, "
        "more than the 4.0 GiB of this cpu; lower --model-size"
    )
    with pytest.raises(SystemExit, match=r"need 5.0 GiB, more than the 4.0 GiB of this cpu; lower --buffer-size$"):
        T.check_memory(T.resolve_defaults(T.Args(env="dog-run", total_timesteps=10**7, buffer_size=10**7)), 223, 38, cpu)


def test_writes_leave_no_temporary_file(tmp_path):
    def interrupted(tmp):
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        T.atomic_write(tmp_path / "summary.json", interrupted)
    (tmp_path / "model.pt").mkdir()  # a directory in the way
    with pytest.raises(SystemExit) as err:
        T.save_checkpoint(tmp_path / "model.pt", {"args": {}})
    assert str(err.value) == f"tdmpc2_plsm.py: error: --run-dir {tmp_path}: cannot write model.pt (Is a directory)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def test_run_eta():
    args = T.resolve_defaults(T.Args(total_timesteps=105_000))  # learning starts at 5000: 50k planned decisions
    assert T.hms(None) == T.hms(float("nan")) == "?" and T.hms(3725.9) == "1:02:05" and T.hms(-5) == "0:00:00"
    assert T.run_eta(args, 2000, None, None) == "?"  # seeding, before any update was timed
    assert T.run_eta(args, 5000, None, 0.1, burst_s=60) == "2:47:40"  # 60 s of burst, then 50k x (plan + update) 0.2 s
    since = (5000, time.time() - 100)  # 1000 env steps planned in 100 s: the other 99k take 9900 s
    assert T.run_eta(args, 6000, since, 0.1) in ("2:45:00", "2:45:01")
    assert T.run_eta(args, 105_000, since, 0.1) == "0:00:00"


def bad_run(run_script, *flags):
    proc = run_script("tdmpc2_plsm.py", *flags, check=False, timeout=300)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_bad_inputs_from_the_command_line(run_script, tmp_path):
    corrupt = tmp_path / "model.pt"
    corrupt.write_bytes(b"not a checkpoint")
    line = bad_run(run_script, "--eval-only", "--checkpoint", str(corrupt))
    assert line == f"tdmpc2_plsm.py: error: --checkpoint {corrupt}: corrupt, or not a checkpoint (UnpicklingError)"
    line = bad_run(run_script, "--seed", "-1", "--learning-rate", "nan", "--env", "walker-fly")  # ranges come first
    assert line.startswith("tdmpc2_plsm.py: error: --seed must be") and "--learning-rate" in line
    line = bad_run(
        run_script,
        *TINY,
        "--episode-length",
        "1200",
        "--learning-starts",
        "1200",
        "--total-timesteps",
        "2400",
        "--run-dir",
        str(tmp_path / "long"),
    )
    assert line == "tdmpc2_plsm.py: error: --episode-length 1200 must be at most 1000, where cartpole-swingup's episodes end"
    (tmp_path / "a_file").write_text("")  # a run dir under a file cannot be made, even by root
    line = bad_run(run_script, *TINY, "--run-dir", str(tmp_path / "a_file" / "run"))
    assert line == f"tdmpc2_plsm.py: error: --run-dir {tmp_path / 'a_file' / 'run'}: cannot write to it (Not a directory)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "model.pt"]  # no run dir left behind


def foreign_checkpoints(tmp_path: Path) -> dict:
    """Files shaped like the other scripts' checkpoint.pt / model.pt: their "script" key, or (an older version, or
    tdmpc_plsm.py's files from before the key) only their own arguments."""
    files = {}
    for script in ("tdmpc_plsm.py", "spr_plsm.py", "repo_plsm.py", "cwm_plsm.py"):
        files[script] = tmp_path / f"{script}.pt"
        torch.save(
            {"script": script, "args": {"env": "x"}, "model": {}, "optim": {}, "rng": {}, "global_step": 0}, files[script]
        )
    files["older"] = tmp_path / "older.pt"  # tdmpc_plsm.py's keys and arguments, from before the "script" key
    torch.save(
        {"args": {"env": "x", "mixture_coef": 0.05}, "model": {}, "optim": {}, "rng": {}, "plan_std": 0.05, "global_step": 0},
        files["older"],
    )
    files["weights"] = tmp_path / "weights.pt"  # a dict that is no checkpoint
    torch.save({"weights": torch.zeros(3)}, files["weights"])
    return files


def test_every_file_read_fails_with_one_line(tmp_path):
    """--checkpoint and --resume on other scripts' files, a directory, an empty, a corrupt and a missing file: one line
    naming the flag, the path and the problem (in-process, as the script reads them)."""
    empty, corrupt = tmp_path / "empty.pt", tmp_path / "corrupt.pt"
    empty.write_bytes(b"")
    corrupt.write_bytes(b"not a checkpoint")
    cases = {
        **foreign_checkpoints(tmp_path),
        "directory": tmp_path,
        "empty": empty,
        "corrupt": corrupt,
        "missing": tmp_path / "missing.pt",
    }
    older = "not a checkpoint of this version of tdmpc2_plsm.py (made by another script or an older version)"
    problems = {
        "directory": "cannot read it (Is a directory)",
        "empty": "corrupt, or not a checkpoint (EOFError)",
        "corrupt": "corrupt, or not a checkpoint (UnpicklingError)",
        "older": older,
        "weights": older,
        "missing": "cannot read it (No such file or directory)",
    }
    for name, path in cases.items():
        for flag, keys in (("--checkpoint", ("args", "model", "global_step")), ("--resume", ("args", "model", "optim"))):
            with pytest.raises(SystemExit) as err:
                T.read_checkpoint(path, flag, keys)
            problem = problems.get(name, f"made by {name}, not tdmpc2_plsm.py")
            assert str(err.value) == f"tdmpc2_plsm.py: error: {flag} {path}: {problem}"


@pytest.mark.slow
def test_foreign_files_from_the_shell_fail_with_one_line(run_script, tmp_path):
    """The issue's two cases from the shell: a TD-MPC file given to --eval-only, and a TD-MPC run dir resumed; no
    traceback and nothing left behind."""
    cases = foreign_checkpoints(tmp_path)
    older = "not a checkpoint of this version of tdmpc2_plsm.py (made by another script or an older version)"
    line = bad_run(run_script, "--eval-only", "--checkpoint", str(cases["tdmpc_plsm.py"]), "--run-dir", str(tmp_path / "e"))
    assert line == f"tdmpc2_plsm.py: error: --checkpoint {cases['tdmpc_plsm.py']}: made by tdmpc_plsm.py, not tdmpc2_plsm.py"
    run_dir = tmp_path / "tdmpc_run"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(cases["older"].read_bytes())
    line = bad_run(run_script, *TINY, "--resume", "--run-dir", str(run_dir))
    assert line == f"tdmpc2_plsm.py: error: --resume {run_dir / 'checkpoint.pt'}: {older}"
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"] and not (tmp_path / "e").exists()


def read_scalars(run_dir: Path) -> dict:
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {k: [e.value for e in acc.Scalars(k)] for k in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def plsm_run(run_script, tmp_path_factory):
    """The tiny run, every progress line printed (their interval changes no number); its stdout in plsm.out beside it."""
    run_dir = tmp_path_factory.mktemp("tdmpc2") / "plsm"
    proc = run_script("tdmpc2_plsm.py", *TINY, "--run-dir", str(run_dir), "--progress-interval", "0")
    run_dir.with_suffix(".out").write_text(proc.stdout)
    return run_dir


@pytest.mark.slow
def test_progress_lines_in_every_phase(plsm_run):
    """Every phase's first line has the whole run's ETA beside its own ("?" while seeding, before an update was
    timed), and no line has a nan."""
    out = plsm_run.with_suffix(".out").read_text().splitlines()
    assert not any("nan" in line for line in out)
    seeding = [line for line in out if line.startswith("global_step=") and "seeding ETA" in line]
    random_steps = r"global_step=\d+, SPS=\d+, seeding ETA (\d+:\d\d:\d\d|\?), run ETA \?"
    assert seeding and all(re.fullmatch(random_steps, line) for line in seeding)
    burst = [line for line in out if line.startswith("pretraining updates ")]
    assert len(burst) == 50 and burst[-1].startswith("pretraining updates 50/50 at global_step=102, ")
    assert all(re.search(r"updates/s, ETA \d+:\d\d:\d\d for these updates, run ETA \d+:\d\d:\d\d$", x) for x in burst)
    after = out.index(burst[-1])  # then the burst's decision (from the update's time), the first planned one (its rate)
    assert all(
        re.fullmatch(rf"global_step={step}, SPS=\d+, run ETA \d+:\d\d:\d\d", line)
        for step, line in zip((102, 104), out[after + 1 : after + 3])
    ), out[after + 1 : after + 3]
    evals = r"  eval episode 1/1, env step \d+/100, eval ETA \d+:\d\d:\d\d, run ETA \d+:\d\d:\d\d"
    assert sum(bool(re.fullmatch(evals, line)) for line in out) == 2 * 50  # both evaluations, every decision
    final = [line for line in out if line.startswith("global_step=400, episodic_return=")]
    assert len(final) == 1 and final[0].endswith(", run ETA 0:00:00")


# the TensorBoard tags the tiny PLSM run must log, each finite
PLSM_RUN_SCALARS = ("charts/episodic_return", "charts/episodic_length", "charts/SPS", "losses/consistency_loss",
                    "losses/reward_loss", "losses/value_loss", "losses/pi_loss", "losses/total_loss", "losses/plsm_reg",
                    "stats/h_norm", "stats/z_norm", "stats/pi_scale", "stats/grad_norm", "stats/plan_elite_value",
                    "eval/episodic_return")  # fmt: skip


@pytest.mark.slow
def test_smoke_plsm(plsm_run):
    s = json.loads((plsm_run / "summary.json").read_text())
    assert s["script"] == "tdmpc2_plsm.py" and s["plsm"] is True and s["beta"] == 0.1 and s["global_step"] == 400
    assert [step for step, _ in s["eval_curve"]] == [200, 400] and len(s["eval_returns"]) == 1
    assert s["eval_return_mean"] == s["eval_curve"][-1][1] and 0 <= s["eval_return_mean"] <= 100
    assert s["args"]["action_repeat"] == 2 and s["args"]["discount"] == 0.95 and s["args"]["iterations"] == 2
    assert s["sps"] > 0 and s["wall_time_s"] > 0 and s["skipped_updates"] == 0
    check_machine(s)
    scalars = read_scalars(plsm_run)
    for key in PLSM_RUN_SCALARS:
        assert key in scalars and all(np.isfinite(scalars[key])), key
    assert len(scalars["charts/episodic_return"]) == 4 and scalars["charts/episodic_length"][0] == 100
    assert len(scalars["losses/consistency_loss"]) == 3  # the first episode was all seeding: no updates
    assert (plsm_run / "eval_curve.png").stat().st_size > 0


@pytest.mark.slow
def test_learning_check_plots_a_run_against_the_reference(plsm_run, tmp_path):
    out = tmp_path / "check.png"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "learning_check.py"), str(plsm_run), "--out", str(out)],
        capture_output=True,
        text=True,
        check=True,
    )
    lines = proc.stdout.splitlines()
    assert lines[0] == "| env steps | TD-MPC2 + PLSM (ours), mlp 32, latent 16 | reference |"  # none for cartpole
    curve = json.loads((plsm_run / "summary.json").read_text())["eval_curve"]
    assert lines[2:4] == [f"| {step} | {ret:.1f} |  |" for step, ret in curve] and out.stat().st_size > 0


@pytest.mark.slow
def test_learning_check_labels_a_bf16_run(plsm_run, tmp_path):
    summary = json.loads((plsm_run / "summary.json").read_text())
    summary["args"]["bf16"] = True
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "learning_check.py"),
            str(tmp_path),
            "--out",
            str(tmp_path / "check.png"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert proc.stdout.splitlines()[0] == "| env steps | TD-MPC2 + PLSM (ours), mlp 32, latent 16, --bf16 | reference |"


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_numbers(data_dir, plsm_run, tmp_path):
    run_dir = tmp_path / "killed"
    flags = [*TINY, "--run-dir", str(run_dir), "--checkpoint-freq", "200"]
    env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir), "MUJOCO_GL": "disable"}
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "summary.json").exists()
    subprocess.run(
        [sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags, "--resume"], cwd=ROOT, env=env, check=True, capture_output=True
    )
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, run_dir))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"] and b["global_step"] == 400
    changed = subprocess.run(
        [sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags, "--resume", "--latent-dim", "8"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert changed.returncode != 0 and "--latent-dim 16 -> 8" in changed.stderr and "Traceback" not in changed.stderr
    # --eval-only takes a run's checkpoint.pt as well as a model.pt, and prints the evaluation as training does
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["script"] == "tdmpc2_plsm.py"
    evaluate = [sys.executable, str(ROOT / "tdmpc2_plsm.py"), "--eval-only", "--checkpoint", str(run_dir / "checkpoint.pt")]
    evaluate += ["--eval-episodes", "2", "--episode-length", "100", "--run-dir", str(tmp_path / "e")]
    proc = subprocess.run(evaluate, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    e = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert e["global_step"] == 200 and len(e["eval_returns"]) == 2  # the checkpoint at 200 (none at the end)
    line = f"eval global_step=200: return {e['eval_return_mean']:.1f} +- {e['eval_return_std']:.1f} over 2 episodes"
    assert line in proc.stdout.splitlines()


def start_tiny(run_dir: Path, *flags: str) -> subprocess.Popen:
    env = {"OMP_NUM_THREADS": "1", **os.environ, "MUJOCO_GL": "disable", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, str(ROOT / "tdmpc2_plsm.py"), *TINY, "--run-dir", str(run_dir), *flags],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.slow
def test_ctrl_c_stops_with_one_line_and_resumes_to_the_same_numbers(plsm_run, tmp_path):
    run_dir = tmp_path / "interrupted"
    proc = start_tiny(run_dir, "--checkpoint-freq", "200")
    deadline = time.time() + 300
    while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert (run_dir / "checkpoint.pt").exists(), "no checkpoint.pt appeared"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    prefix = f"tdmpc2_plsm.py: interrupted by SIGINT; resume from {run_dir / 'checkpoint.pt'} with: python "
    assert line.startswith(prefix) and line.endswith(" --resume"), line
    assert not (run_dir / "summary.json").exists() and not list(run_dir.glob(".*.tmp"))
    command = shlex.split(line.split(" with: ", 1)[1])
    env = {"OMP_NUM_THREADS": "1", **os.environ, "MUJOCO_GL": "disable"}
    subprocess.run([sys.executable, *command[1:]], cwd=ROOT, env=env, check=True, capture_output=True)  # as printed
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, run_dir))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"] and b["global_step"] == 400
    losses = [{k: v for k, v in read_scalars(d).items() if k.startswith("losses/")} for d in (plsm_run, run_dir)]
    assert losses[0] == losses[1] and len(losses[0]["losses/total_loss"]) == 3


@pytest.mark.slow
def test_sigterm_before_the_first_checkpoint_says_nothing_can_be_resumed(tmp_path):
    proc = start_tiny(tmp_path / "run")  # the default --checkpoint-freq 1000: none in this 400-step run
    while proc.poll() is None and not proc.stdout.readline().startswith("TD-MPC2 + PLSM on "):
        pass  # the run has started: the handlers are in place
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (
        "tdmpc2_plsm.py: interrupted by SIGTERM; no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot "
        "be resumed"
    )


@pytest.mark.slow
def test_smoke_baseline_save_model_and_eval_only(run_script, tmp_path):
    run_dir = tmp_path / "baseline"
    run_script("tdmpc2_plsm.py", *TINY, "--no-plsm", "--save-model", "--run-dir", str(run_dir))
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["plsm"] is False and len(s["eval_curve"]) == 2 and 0 <= s["eval_return_mean"] <= 100
    scalars = read_scalars(run_dir)
    assert "losses/plsm_reg" not in scalars and "stats/h_norm" not in scalars
    assert all(np.isfinite(scalars["losses/value_loss"])) and len(scalars["eval/episodic_return"]) == 2
    ckpt = torch.load(run_dir / "model.pt", weights_only=True)
    assert not any(k.startswith("_query") for k in ckpt["model"])  # TD-MPC2's own dynamics: no PLSM network
    assert ckpt["script"] == "tdmpc2_plsm.py" and not list(run_dir.glob(".*.tmp"))
    eval_dir = tmp_path / "eval"
    proc = run_script(
        "tdmpc2_plsm.py",
        "--eval-only",
        "--checkpoint",
        str(run_dir / "model.pt"),
        "--eval-episodes",
        "2",
        "--episode-length",
        "60",
        "--run-dir",
        str(eval_dir),
    )
    e = json.loads((eval_dir / "summary.json").read_text())
    mean, std = e["eval_return_mean"], e["eval_return_std"]
    assert f"eval global_step=400: return {mean:.1f} +- {std:.1f} over 2 episodes" in proc.stdout.splitlines()
    assert e["plsm"] is False and e["global_step"] == 400 and len(e["eval_returns"]) == 2
    assert e["args"]["latent_dim"] == 16 and e["args"]["num_samples"] == 32 and e["args"]["episode_length"] == 60
