import copy
import json
import os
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

os.environ.setdefault("MUJOCO_GL", "disable")
import tdmpc2_plsm as T  # noqa: E402

# 200 decisions: 50 random, 50 pretraining updates, 150 planned with one update each; about 10 s on one core
TINY = ["--env", "cartpole-swingup", "--total-timesteps", "400", "--learning-starts", "100", "--episode-length", "100",
        "--eval-freq", "200", "--eval-episodes", "1", "--batch-size", "16", "--num-samples", "32", "--num-elites", "8",
        "--num-pi-trajs", "4", "--iterations", "2", "--mlp-dim", "32", "--enc-dim", "16", "--latent-dim", "16"]  # fmt: skip


def tiny_args(**kw) -> T.Args:
    args = T.Args(env="cartpole-swingup", batch_size=8, num_samples=32, num_elites=8, num_pi_trajs=4, iterations=2,
                  mlp_dim=32, enc_dim=16, latent_dim=16, episode_length=100, learning_starts=100)  # fmt: skip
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
    assert T.heuristic_discount(500) == pytest.approx(0.99)  # DMC: 1000 env steps at action repeat 2
    assert T.heuristic_discount(100) == 0.95 and T.heuristic_discount(10_000) == 0.995  # the clip bounds
    assert T.resolve_defaults(T.Args()).discount == pytest.approx(0.99)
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


def test_update_changes_the_model_and_skips_nonfinite():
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
    with pytest.raises(SystemExit, match=r"non-finite (reward_loss|value_loss) at update 3 "):
        T.episode_means([stats, stats, stats, bad], 4, 400, False)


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
    ({"latent_dim": 100}, "--latent-dim 100 must be a multiple of --simnorm-dim 8"),
    ({"learning_starts": 500}, "--learning-starts 500 must cover one episode"),
    ({"episode_length": 999}, "must be a multiple of --action-repeat"),
    ({"num_pi_trajs": 512}, "--num-pi-trajs 512 must be below"),
    ({"vmin": 10.0}, "--vmin < --vmax"),
    ({"env": "lqr-lqr_2_1"}, "lqr's actions are unbounded"),
    ({"eval_only": True, "checkpoint": "/nonexistent/model.pt"}, "--eval-only needs --checkpoint"),
    ({"resume": True, "run_dir": "/nonexistent/run"}, r"--resume needs --run-dir holding a checkpoint.pt"),
]


@pytest.mark.parametrize("changes,message", BAD_ARGS)
def test_bad_arguments_give_one_clear_line(changes, message):
    with pytest.raises(SystemExit, match=message) as err:
        T.check_args(T.resolve_defaults(T.Args(**changes)))
    assert str(err.value).startswith("tdmpc2_plsm.py: error: ") and "\n" not in str(err.value)
    with pytest.raises(SystemExit, match="unknown --env 'walker-fly'; valid tasks: acrobot-swingup, "):
        T.parse_env("walker-fly")


def bad_run(run_script, *flags):
    proc = run_script("tdmpc2_plsm.py", *flags, check=False, timeout=300)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]


def test_bad_inputs_from_the_command_line(run_script, tmp_path):
    corrupt = tmp_path / "model.pt"
    corrupt.write_bytes(b"not a checkpoint")
    line = bad_run(run_script, "--eval-only", "--checkpoint", str(corrupt))
    assert line == f"tdmpc2_plsm.py: error: cannot read {corrupt}: corrupt, or not a checkpoint (UnpicklingError)"
    line = bad_run(run_script, "--seed", "-1", "--learning-rate", "nan", "--env", "walker-fly")  # ranges come first
    assert line.startswith("tdmpc2_plsm.py: error: --seed must be") and "--learning-rate" in line
    line = bad_run(run_script, *TINY, "--episode-length", "1200", "--learning-starts", "1200", "--run-dir",
                   str(tmp_path / "long"))  # fmt: skip
    assert line == ("tdmpc2_plsm.py: error: an episode of cartpole-swingup ended after 1000 env steps, before "
                    "--episode-length 1200; the replay needs episodes of one fixed length")  # fmt: skip


def read_scalars(run_dir: Path) -> dict:
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {k: [e.value for e in acc.Scalars(k)] for k in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def plsm_run(run_script, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tdmpc2") / "plsm"
    run_script("tdmpc2_plsm.py", *TINY, "--run-dir", str(run_dir))
    return run_dir


def test_smoke_plsm(plsm_run):
    s = json.loads((plsm_run / "summary.json").read_text())
    assert s["script"] == "tdmpc2_plsm.py" and s["plsm"] is True and s["beta"] == 0.1 and s["global_step"] == 400
    assert [step for step, _ in s["eval_curve"]] == [200, 400] and len(s["eval_returns"]) == 1
    assert s["eval_return_mean"] == s["eval_curve"][-1][1] and 0 <= s["eval_return_mean"] <= 100
    assert s["args"]["action_repeat"] == 2 and s["args"]["discount"] == 0.95 and s["args"]["iterations"] == 2
    assert s["sps"] > 0 and s["wall_time_s"] > 0 and s["skipped_updates"] == 0
    check_machine(s)
    scalars = read_scalars(plsm_run)
    for key in ("charts/episodic_return", "charts/episodic_length", "charts/SPS", "losses/consistency_loss",
                "losses/reward_loss", "losses/value_loss", "losses/pi_loss", "losses/total_loss", "losses/plsm_reg",
                "stats/h_norm", "stats/z_norm", "stats/pi_scale", "stats/grad_norm", "stats/plan_elite_value",
                "eval/episodic_return"):  # fmt: skip
        assert key in scalars and all(np.isfinite(scalars[key])), key
    assert len(scalars["charts/episodic_return"]) == 4 and scalars["charts/episodic_length"][0] == 100
    assert len(scalars["losses/consistency_loss"]) == 3  # the first episode was all seeding: no updates
    assert (plsm_run / "eval_curve.png").stat().st_size > 0


def test_learning_check_plots_a_run_against_the_reference(plsm_run, tmp_path):
    out = tmp_path / "check.png"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tdmpc_learning_check.py"), str(plsm_run),
                           "--out", str(out)], capture_output=True, text=True, check=True)  # fmt: skip
    lines = proc.stdout.splitlines()
    assert lines[0] == "| env steps | TD-MPC2 + PLSM (ours), mlp 32, latent 16 | reference |"  # none for cartpole
    curve = json.loads((plsm_run / "summary.json").read_text())["eval_curve"]
    assert lines[2:4] == [f"| {step} | {ret:.1f} |  |" for step, ret in curve] and out.stat().st_size > 0


def test_learning_check_labels_a_bf16_run(plsm_run, tmp_path):
    summary = json.loads((plsm_run / "summary.json").read_text())
    summary["args"]["bf16"] = True
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tdmpc_learning_check.py"), str(tmp_path),
                           "--out", str(tmp_path / "check.png")], capture_output=True, text=True, check=True)  # fmt: skip
    assert proc.stdout.splitlines()[0] == "| env steps | TD-MPC2 + PLSM (ours), mlp 32, latent 16, --bf16 | reference |"


def test_killed_run_resumes_to_the_same_numbers(data_dir, plsm_run, tmp_path):
    run_dir = tmp_path / "killed"
    flags = [*TINY, "--run-dir", str(run_dir), "--checkpoint-freq", "200"]
    env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir), "MUJOCO_GL": "disable"}
    proc = subprocess.Popen([sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.time() + 120
    while not (run_dir / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (run_dir / "checkpoint.pt").exists() and not (run_dir / "summary.json").exists()
    subprocess.run([sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags, "--resume"], cwd=ROOT, env=env, check=True,
                   capture_output=True)  # fmt: skip
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, run_dir))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"] and b["global_step"] == 400
    changed = subprocess.run([sys.executable, str(ROOT / "tdmpc2_plsm.py"), *flags, "--resume", "--latent-dim", "8"],
                             cwd=ROOT, env=env, capture_output=True, text=True)  # fmt: skip
    assert changed.returncode != 0 and "--latent-dim 16 -> 8" in changed.stderr and "Traceback" not in changed.stderr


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
    eval_dir = tmp_path / "eval"
    run_script("tdmpc2_plsm.py", "--eval-only", "--checkpoint", str(run_dir / "model.pt"), "--eval-episodes", "2",
               "--episode-length", "60", "--run-dir", str(eval_dir))  # fmt: skip
    e = json.loads((eval_dir / "summary.json").read_text())
    assert e["plsm"] is False and e["global_step"] == 400 and len(e["eval_returns"]) == 2
    assert e["args"]["latent_dim"] == 16 and e["args"]["num_samples"] == 32 and e["args"]["episode_length"] == 60
