import copy
import importlib.util
import json
import os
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
import tyro
from conftest import ROOT, check_machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import tdmpc_plsm as T

# a few thousand env steps, with tiny seeding, batch and planning: 10-20 s on 2 cores
TINY = ["--env", "cartpole-swingup", "--total-timesteps", "3200", "--learning-starts", "800", "--episode-length", "400",
        "--eval-freq", "1600", "--eval-episodes", "1", "--batch-size", "32", "--num-samples", "32", "--num-elites", "8",
        "--iterations", "2", "--mlp-dim", "64", "--enc-dim", "32", "--latent-dim", "16"]  # fmt: skip


def tiny_args(**kw) -> T.Args:
    args = T.Args(
        env="cartpole-swingup",
        batch_size=16,
        num_samples=32,
        num_elites=8,
        iterations=2,
        mlp_dim=32,
        enc_dim=16,
        latent_dim=8,
        horizon=3,
    )
    return T.resolve_defaults(replace(args, **kw))


def filled_buffer(ep_len=10, episodes=4, capacity=3, horizon=3) -> T.ReplayBuffer:
    """Episode e holds obs t + 100 e, action t + 100 e, reward t + 100 e, so a window's provenance is readable."""
    buf = T.ReplayBuffer(capacity, ep_len, 5, 1, horizon, 0.6, 0.4, "cpu")
    for e in range(episodes):
        steps = torch.arange(ep_len + 1, dtype=torch.float32) + 100 * e
        buf.add(steps[:, None].repeat(1, 5), steps[:-1, None], steps[:-1])
    return buf


def test_replay_windows_never_cross_episode_ends():
    buf = filled_buffer()  # 4 episodes into 3 slots: episode 0 was overwritten
    torch.manual_seed(0)
    for _ in range(20):
        obs, next_obs, action, reward, idxs, _ = buf.sample(12)
        episode, t = obs[:, 0] // 100, obs[:, 0] % 100
        assert set(episode.tolist()) <= {1.0, 2.0, 3.0} and (t <= 10 - 1 - 3).all()
        steps = torch.arange(4)[:, None]
        torch.testing.assert_close(next_obs[..., 0], obs[None, :, 0] + 1 + steps)  # the last one is the final obs
        torch.testing.assert_close(action[..., 0], obs[None, :, 0] + steps)
        torch.testing.assert_close(reward[..., 0], obs[None, :, 0] + steps)
    assert (buf.priority.view(3, 10)[:, -3:] == 0).all()  # the tails can never start a window


def test_uniform_replay_never_samples_the_episode_tails():
    """--per-alpha 0 (uniform replay): 0 ** 0 is 1, so the zero-priority tails must be kept out explicitly, or windows
    would cross episode ends (the reference has this flaw)."""
    buf = filled_buffer()  # full: 3 episodes of 10 steps, 7 of each can start a window of 4
    buf.alpha = 0.0
    torch.manual_seed(0)
    obs, *_, weights = buf.sample(21)  # without replacement once full: every start-able step exactly once
    assert sorted(obs[:, 0].tolist()) == [100 * e + t for e in (1, 2, 3) for t in range(7)]
    torch.testing.assert_close(weights, torch.ones(21))  # uniform: all weights equal


def test_importance_weights_are_per_sample():
    buf = filled_buffer(episodes=2, capacity=4)
    buf.update_priorities(torch.arange(7), torch.linspace(0.5, 4.0, 7))  # episode 0's start-able steps
    torch.manual_seed(1)
    _, _, _, _, idxs, weights = buf.sample(64)
    n = 2 * 10  # stored steps, zero-priority tails included (as tdmpc)
    p = buf.priority[:n] ** 0.6
    expected = (n * p[idxs] / p.sum()) ** -0.4
    torch.testing.assert_close(weights, expected / expected.max())
    assert weights.shape == (64,) and len(set(weights.tolist())) > 1  # not a constant (tdmpc's broadcast bug)


def test_new_episodes_get_the_max_priority():
    buf = filled_buffer(episodes=1, capacity=4)
    buf.update_priorities(torch.tensor([2]), torch.tensor([7.0]))
    buf.add(torch.zeros(11, 5), torch.zeros(10, 1), torch.zeros(10))
    assert torch.allclose(buf.priority[10:17], torch.tensor(7.0 + 1e-6)) and (buf.priority[17:20] == 0).all()


@pytest.mark.parametrize("plsm", [True, False])
def test_the_reference_networks_under_the_reference_names(plsm):
    """tdmpc's TOLD (src/algorithm/tdmpc.py, helper.py): separate nn.Sequential MLPs, orthogonal weights and zero biases,
    the last layers of the reward and both Qs zeroed; PLSM adds the query, an MLP of the dynamics' size."""
    torch.manual_seed(0)
    model = T.TOLD(5, 2, tiny_args(plsm=plsm))
    shapes = {n: tuple(p.shape) for n, p in model.named_parameters()}
    mlp = lambda name, i, o: {f"{name}.0.weight": (32, i), f"{name}.2.weight": (32, 32), f"{name}.4.weight": (o, 32)}
    expected = {
        "_encoder.0.weight": (16, 5),
        "_encoder.2.weight": (8, 16),
        **mlp("_dynamics", 10, 8),
        **mlp("_reward", 10, 1),
        **mlp("_pi", 8, 2),
        **({**mlp("_query", 10, 8)} if plsm else {}),
    }
    for q in ("_Q1", "_Q2"):  # Linear-LayerNorm-Tanh-Linear-ELU-Linear
        expected.update(
            {f"{q}.0.weight": (32, 10), f"{q}.1.weight": (32,), f"{q}.3.weight": (32, 32), f"{q}.5.weight": (1, 32)}
        )
    assert {n: s for n, s in shapes.items() if n.endswith("weight")} == expected
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.Linear):
            zeroed = name in ("_reward.4", "_Q1.5", "_Q2.5")
            assert (m.bias == 0).all() and ((m.weight == 0).all() if zeroed else not (m.weight == 0).any()), name
            if not zeroed:
                w = m.weight if m.weight.shape[0] <= m.weight.shape[1] else m.weight.T
                torch.testing.assert_close(w @ w.T, torch.eye(len(w)), atol=1e-5, rtol=0)  # orthogonal rows or columns


@pytest.mark.parametrize("plsm", [True, False])
def test_plsm_term_present_or_absent(plsm):
    args = tiny_args(plsm=plsm, beta=0.5)
    torch.manual_seed(0)
    model = T.TOLD(5, 1, args)
    assert hasattr(model, "_query") == plsm
    z, a = torch.randn(4, 8), torch.rand(4, 1)
    z_next, reward, h = model.next(z, a)
    assert z_next.shape == z.shape and reward.shape == (4, 1) and (h is not None) == plsm
    if plsm:  # z' = z + d(h, a)
        torch.testing.assert_close(z_next, z + model._dynamics(torch.cat([h, a], -1)))
    buf = filled_buffer(ep_len=10, episodes=3, capacity=3, horizon=3)
    target = copy.deepcopy(model)
    torch.manual_seed(3)
    batch = buf.sample(8)
    torch.manual_seed(4)
    weighted, priority, stats, zs, _ = T.model_loss(model, target, batch, args)
    assert ("plsm_reg" in stats) == plsm and ("h_norm" in stats) == plsm
    assert priority.shape == (8, 1) and zs.shape == (4, 8, 8) and torch.isfinite(weighted)
    torch.manual_seed(4)
    without, *_ = T.model_loss(model, target, batch, replace(args, beta=0.0))
    if plsm:  # beta * sum_t rho^t ||h_t||^2, per sample, under the same importance weights
        hs, zt = [], model.h(batch[0])
        for t in range(3):
            zt, _, h = model.next(zt, batch[2][t])
            hs.append(0.5**t * h.pow(2).sum(-1))
        torch.testing.assert_close(weighted - without, 0.5 * (torch.stack(hs).sum(0) * batch[5]).mean())
    else:
        torch.testing.assert_close(weighted, without)


@pytest.mark.slow
def test_compiled_loss_and_value_match_eager():
    """--compile wraps model_loss and estimate_value in torch.compile: same values and gradients as eager."""
    args = tiny_args()
    torch.manual_seed(0)
    model = T.TOLD(5, 1, args)
    target = copy.deepcopy(model).requires_grad_(False)
    batch = filled_buffer(ep_len=10, episodes=3, capacity=3, horizon=3).sample(8)
    results = []
    for loss_fn in (T.model_loss, torch.compile(T.model_loss)):
        model.zero_grad(set_to_none=True)
        weighted, priority, stats, zs, _ = loss_fn(model, target, batch, args)
        weighted.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        results.append([weighted, priority, stats["plsm_reg"], zs, *grads])
    eager, compiled = results
    assert len(eager) == len(compiled) > 4
    for a, b in zip(eager, compiled):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    z, actions = torch.randn(16, 8), torch.rand(3, 16, 1) * 2 - 1
    torch.testing.assert_close(
        torch.compile(T.estimate_value)(model, z, actions, args),
        T.estimate_value(model, z, actions, args),
        rtol=1e-4,
        atol=1e-5,
    )


def test_plan_returns_bounded_actions_and_survives_nan_values():
    args = tiny_args()
    torch.manual_seed(0)
    model = T.TOLD(5, 1, args)
    obs = torch.randn(5)
    action, mean, stats = T.plan(model, obs, None, 3, 0.05, args, explore=False)
    assert action.shape == (1,) and mean.shape == (3, 1) and (action.abs() <= 1).all()
    action, mean2, _ = T.plan(model, obs, mean, 3, 0.05, args, explore=True)  # warm start from the shifted mean
    assert torch.isfinite(action).all() and set(stats) == {"plan_elite_value", "plan_std"}

    def nan_values(model, z, actions, args):  # half the sequences' values are NaN: tdmpc's guard zeroes them
        v = T.estimate_value(model, z, actions, args)
        v[::2] = float("nan")
        return v

    action, mean, stats = T.plan(model, obs, None, 3, 0.05, args, False, value_fn=nan_values)
    assert torch.isfinite(action).all() and torch.isfinite(mean).all() and torch.isfinite(stats["plan_elite_value"])


def test_update_skips_nonfinite_loss_and_stops_with_one_line(tmp_path):
    args = tiny_args(skip_nonfinite=True)
    torch.manual_seed(0)
    model = T.TOLD(5, 1, args)
    target = copy.deepcopy(model).requires_grad_(False)
    optim, pi_optim = torch.optim.Adam(model.parameters()), torch.optim.Adam(model._pi.parameters())
    buf = filled_buffer(ep_len=10, episodes=3, capacity=4)  # not full: sampled with replacement
    buf.reward[5] = float("nan")
    buf.priority.zero_()
    buf.priority[5] = 1.0  # every sample's window holds the NaN reward
    before = [p.clone() for p in model.parameters()]
    assert T.update(model, target, optim, pi_optim, buf, args, 0) is None
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    stats = T.update(model, target, optim, pi_optim, buf, replace(args, skip_nonfinite=False), 0)
    line = r"non-finite (reward_loss|total_loss|value_loss) at update 7 \(global_step=400\); no checkpoint was written$"
    with pytest.raises(SystemExit, match=line):
        T.episode_means([{"reward_loss": torch.tensor(1.0)}] * 2 + [stats], 8, 400, tmp_path)
    history = [{k: torch.tensor(v) for k in stats} for v in (1.0, 4.0)]
    compacted = T.compact(history)  # what the loop does every 50 updates: same means, same index
    assert all(v.tolist() == [1.0, 4.0] for v in compacted[0].values())
    assert T.episode_means(compacted + history, 4, 400, tmp_path) == {k: 2.5 for k in stats}
    (tmp_path / "checkpoint.pt").touch()
    with pytest.raises(SystemExit, match=line.replace("no checkpoint was written", "checkpoint.pt holds the last good state")):
        T.episode_means(compacted + [stats], 8, 400, tmp_path)
    fresh = T.TOLD(5, 1, args)
    assert T.first_nonfinite({"model": fresh}) is None  # what the loop checks before it writes a checkpoint
    fresh._pi[2].bias.data[3] = float("inf")
    assert T.first_nonfinite({"model": fresh, "target": model}) == "model._pi.2.bias"


def test_action_repeat_sums_rewards_and_episodes_end():
    env = T.DMCEnv("cartpole", "swingup", 3, 4, 40)
    twin = T.DMCEnv("cartpole", "swingup", 3, 1, 40)
    obs, obs1 = env.reset(), twin.reset()
    np.testing.assert_array_equal(obs, obs1)
    assert obs.dtype == np.float32 and obs.shape == (env.obs_dim,) == (5,)
    a = np.array([0.7], np.float32)
    for step in range(10):
        obs, reward, done = env.step(a)
        total = 0.0
        for _ in range(4):
            obs1, r1, done1 = twin.step(a)
            total += r1
        np.testing.assert_array_equal(obs, obs1)
        assert reward == pytest.approx(total) and done == (step == 9) == done1


def test_env_names():
    assert T.parse_env("cup-catch") == ("ball_in_cup", "catch")
    assert T.parse_env("finger-turn-hard") == T.parse_env("finger-turn_hard") == ("finger", "turn_hard")
    assert T.parse_env("point_mass-easy") == ("point_mass", "easy")
    for typo, close in [("acrobot-swing", "acrobot-swingup"), ("walker_walk", "walker-walk"), ("Cheetah-Run", "cheetah-run")]:
        with pytest.raises(SystemExit) as err:
            T.parse_env(typo)
        message = str(err.value)  # up to 3 names, the closest first
        assert message.startswith(f"tdmpc_plsm.py: error: --env {typo} is not a DeepMind Control task; did you mean {close}")
        assert message.endswith("? (every task: dm_control.suite.ALL_TASKS as DOMAIN-TASK)") and message.count(" or ") <= 2
    with pytest.raises(SystemExit, match=r"--env zzz is not a DeepMind Control task \(every task: "):
        T.parse_env("zzz")  # nothing close: no guess, and no list of every task either


def test_task_defaults():
    assert T.resolve_defaults(T.Args(env="acrobot-swingup")).action_repeat == 4
    assert T.resolve_defaults(T.Args(env="acrobot-swingup")).learning_starts == 20_000
    h = T.resolve_defaults(T.Args(env="humanoid-walk"))
    assert (h.action_repeat, h.latent_dim, h.iterations, h.beta, h.learning_starts) == (2, 100, 12, 1e-3, 10_000)
    d = T.resolve_defaults(T.Args(env="dog-run", beta=0.3, action_repeat=4))
    assert (d.batch_size, d.learning_rate, d.iterations, d.beta, d.action_repeat) == (2048, 3e-4, 8, 0.3, 4)
    assert T.resolve_defaults(T.Args(env="cartpole-swingup")).action_repeat == 8
    assert T.resolve_defaults(T.Args(env="finger-spin")).buffer_size == 2_000_000  # tdmpc: 1M agent steps


BAD_ARGS = [
    ({"beta": -0.1}, r"--beta must be a finite number in \[0, inf\), got -0.1"),
    ({"batch_size": 0}, r"--batch-size must be an integer in \[1, inf\), got 0"),
    ({"batch_size": -4}, r"--batch-size must be an integer in \[1, inf\), got -4"),
    ({"learning_rate": float("nan")}, r"--learning-rate must be a finite number in \(0, inf\), got nan"),
    ({"min_std": 3.0}, r"--min-std must be a finite number in \(0, 2\]"),  # the planner would clamp it to 2
    ({"seed": 2**32 - 10_000}, r"--seed must be an integer in \[0, 4294957295\]"),  # the eval env adds 10000
    ({"env": "lqr-lqr_2_1"}, "lqr's actions are unbounded"),
    ({"total_timesteps": 0}, "--total-timesteps must be an integer in"),
    ({"total_timesteps": -100}, "--total-timesteps must be an integer in"),
    ({"learning_starts": -1}, "--learning-starts must be an integer in"),
    ({"eval_episodes": 0}, "--eval-episodes must be an integer in"),
    ({"episode_length": 1001}, "must be a multiple of --action-repeat"),
    ({"episode_length": 20, "action_repeat": 4, "horizon": 5}, "and longer than --horizon 5 steps"),  # 5 steps: no window
    ({"num_elites": 10_000}, "--num-elites 10000 exceeds"),
    ({"buffer_size": 1000, "total_timesteps": 100_000}, "--total-timesteps and --buffer-size must both be at least 3000"),
    ({"total_timesteps": 1}, r"must both be at least 3000 \(3 episodes, for the windows of one --batch-size 512\), got 1 "),
    ({"eval_only": True}, "--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt"),
    ({"resume": True, "run_dir": "/nonexistent/run"}, r"--resume needs --run-dir holding a checkpoint.pt"),
]


@pytest.mark.parametrize("changes,message", BAD_ARGS)
def test_bad_arguments_give_one_clear_line(changes, message):
    with pytest.raises(SystemExit, match=message) as err:
        T.check_args(T.resolve_defaults(T.Args(**changes)))
    assert str(err.value).startswith("tdmpc_plsm.py: error: ") and "\n" not in str(err.value)


def bad_run(run_script, tmp_path, *flags):
    proc = run_script("tdmpc_plsm.py", *flags, check=False, timeout=300)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]


@pytest.mark.slow
def test_bad_inputs_from_the_command_line(run_script, tmp_path):
    assert "--env walker-fly is not a DeepMind Control task" in bad_run(run_script, tmp_path, "--env", "walker-fly")
    corrupt = tmp_path / "model.pt"
    corrupt.write_bytes(b"not a checkpoint")
    line = bad_run(run_script, tmp_path, "--eval-only", "--checkpoint", str(corrupt))
    assert line == f"tdmpc_plsm.py: error: --checkpoint {corrupt}: corrupt, or not a checkpoint (UnpicklingError)"
    line = bad_run(run_script, tmp_path, "--eval-only", "--checkpoint", str(tmp_path / "missing.pt"))
    assert line == f"tdmpc_plsm.py: error: --checkpoint {tmp_path / 'missing.pt'}: cannot read it (No such file or directory)"
    torch.save({"weights": 1}, corrupt)
    line = bad_run(run_script, tmp_path, "--eval-only", "--checkpoint", str(corrupt))
    older = "not a checkpoint of this version of tdmpc_plsm.py (made by another script or an older version)"
    assert line == f"tdmpc_plsm.py: error: --checkpoint {corrupt}: {older}"
    (tmp_path / "a_file").write_text("")  # a run dir under a file cannot be made, even by root
    line = bad_run(run_script, tmp_path, *TINY, "--run-dir", str(tmp_path / "a_file" / "run"))
    assert line.startswith("tdmpc_plsm.py: error: --run-dir ") and "cannot write to it (Not a directory)" in line
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"\x80truncated")
    line = bad_run(run_script, tmp_path, *TINY, "--resume", "--run-dir", str(tmp_path / "run"))
    assert line.startswith("tdmpc_plsm.py: error: --resume ") and "corrupt, or not a checkpoint" in line
    line = bad_run(run_script, tmp_path, *TINY, "--episode-length", "1200", "--run-dir", str(tmp_path / "long"))
    assert line == (
        "tdmpc_plsm.py: error: an episode of cartpole-swingup ended after 1000 env steps, before "
        "--episode-length 1200; TD-MPC's replay needs episodes of one fixed length"
    )  # DMC's time limit


def read_scalars(run_dir: Path) -> dict:
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {k: [e.value for e in acc.Scalars(k)] for k in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def plsm_run(run_script, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tdmpc") / "plsm"
    run_script("tdmpc_plsm.py", *TINY, "--run-dir", str(run_dir))
    return run_dir


@pytest.mark.slow
def test_smoke_plsm(plsm_run):
    s = json.loads((plsm_run / "summary.json").read_text())
    assert s["script"] == "tdmpc_plsm.py" and s["plsm"] is True and s["beta"] == 0.1 and s["global_step"] == 3200
    assert [step for step, _ in s["eval_curve"]] == [1600, 3200] and len(s["eval_returns"]) == 1
    assert s["eval_return_mean"] == s["eval_curve"][-1][1] and 0 <= s["eval_return_mean"] <= 1000
    assert s["args"]["action_repeat"] == 8 and s["sps"] > 0 and s["wall_time_s"] > 0
    check_machine(s)
    scalars = read_scalars(plsm_run)
    for key in (
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "losses/consistency_loss",
        "losses/reward_loss",
        "losses/value_loss",
        "losses/pi_loss",
        "losses/plsm_reg",
        "stats/h_norm",
        "stats/z_norm",
        "stats/plan_elite_value",
        "eval/episodic_return",
    ):
        assert key in scalars and all(np.isfinite(scalars[key])), key
    assert len(scalars["charts/episodic_return"]) == 8 and scalars["charts/episodic_length"][0] == 400
    assert (plsm_run / "eval_curve.png").stat().st_size > 0


@pytest.mark.slow
def test_learning_check_plots_a_run_against_the_reference(plsm_run, tmp_path):
    out = tmp_path / "check.png"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "learning_check.py"),
            str(plsm_run),
            str(plsm_run),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    curve = json.loads((plsm_run / "summary.json").read_text())["eval_curve"]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| 1600 |") or line.startswith("| 3200 |")]
    assert rows == [f"| {step} | {ret:.1f} | {ret:.1f} |  |" for step, ret in curve]  # no reference point this early
    assert out.stat().st_size > 0


@pytest.mark.slow
def test_same_seed_same_numbers(run_script, plsm_run, tmp_path):
    run_script("tdmpc_plsm.py", *TINY, "--run-dir", str(tmp_path / "again"))
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, tmp_path / "again"))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"]


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_numbers(data_dir, plsm_run, tmp_path):
    run_dir = tmp_path / "killed"
    flags = [*TINY, "--run-dir", str(run_dir), "--checkpoint-freq", "1200"]
    env = {"OMP_NUM_THREADS": "1", **os.environ, "PLSM_DATA_DIR": str(data_dir), "MUJOCO_GL": "disable"}
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tdmpc_plsm.py"), *flags],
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
        [sys.executable, str(ROOT / "tdmpc_plsm.py"), *flags, "--resume"], cwd=ROOT, env=env, check=True, capture_output=True
    )
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, run_dir))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"]
    assert b["global_step"] == 3200
    changed = subprocess.run(
        [sys.executable, str(ROOT / "tdmpc_plsm.py"), *flags, "--resume", "--latent-dim", "8"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert changed.returncode != 0 and "--latent-dim 16 -> 8" in changed.stderr and "Traceback" not in changed.stderr
    # --eval-only takes a run's checkpoint.pt as well as a model.pt, and prints the evaluation as training does
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tdmpc_plsm.py"),
            "--eval-only",
            "--checkpoint",
            str(run_dir / "checkpoint.pt"),
            "--eval-episodes",
            "1",
            "--run-dir",
            str(tmp_path / "e"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    e = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert e["global_step"] == 2400  # the last checkpoint before the end (every 1200 env steps, none at the end)
    assert f"eval global_step=2400: return {e['eval_return_mean']:.1f} +- 0.0 over 1 episodes" in proc.stdout.splitlines()


def start_tiny(run_dir: Path, *flags: str) -> subprocess.Popen:
    env = {"OMP_NUM_THREADS": "1", **os.environ, "MUJOCO_GL": "disable"}
    return subprocess.Popen(
        [sys.executable, str(ROOT / "tdmpc_plsm.py"), *TINY, "--run-dir", str(run_dir), *flags],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while not path.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert path.exists(), f"{path} never appeared"


@pytest.mark.slow
def test_ctrl_c_stops_with_one_line_and_resumes_to_the_same_numbers(plsm_run, tmp_path):
    run_dir = tmp_path / "interrupted"
    proc = start_tiny(run_dir, "--checkpoint-freq", "1200")
    wait_for(run_dir / "checkpoint.pt", proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    prefix = f"tdmpc_plsm.py: interrupted by SIGINT; resume from {run_dir / 'checkpoint.pt'} with: python "
    assert line.startswith(prefix) and line.endswith(" --resume"), line
    assert not (run_dir / "summary.json").exists() and not list(run_dir.glob(".*.tmp"))
    command = shlex.split(line.split(" with: ", 1)[1])
    env = {"OMP_NUM_THREADS": "1", **os.environ, "MUJOCO_GL": "disable"}
    subprocess.run([sys.executable, *command[1:]], cwd=ROOT, env=env, check=True, capture_output=True)  # as printed
    a, b = (json.loads((d / "summary.json").read_text()) for d in (plsm_run, run_dir))
    assert a["eval_curve"] == b["eval_curve"] and a["eval_returns"] == b["eval_returns"] and b["global_step"] == 3200


@pytest.mark.slow
def test_sigterm_before_the_first_checkpoint_says_nothing_can_be_resumed(tmp_path):
    proc = start_tiny(tmp_path / "run")
    while proc.poll() is None and not proc.stdout.readline().startswith("TD-MPC + PLSM on "):
        pass  # the run has started: the handlers are in place
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (
        "tdmpc_plsm.py: interrupted by SIGTERM; no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot "
        "be resumed"
    )


def test_track_without_wandb_says_what_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit) as err:
        T.check_args(T.resolve_defaults(T.Args(track=True)))
    assert str(err.value) == (
        "tdmpc_plsm.py: error: --track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"
    )


def foreign_checkpoints(tmp_path: Path) -> dict:
    """Files shaped like the other scripts' checkpoint.pt / model.pt: their "script" key, or (an older version) only
    their own arguments."""
    files = {}
    for script in ("tdmpc2_plsm.py", "spr_plsm.py", "repo_plsm.py", "cwm_plsm.py"):
        files[script] = tmp_path / f"{script}.pt"
        torch.save({"script": script, "args": {"env": "x"}, "model": {}, "global_step": 0}, files[script])
    files["older"] = tmp_path / "older.pt"  # tdmpc2_plsm.py's keys and arguments, from before the "script" key
    torch.save({"args": {"env": "x", "model_size": 5}, "model": {}, "optim": {}, "rng": {}, "global_step": 0}, files["older"])
    files["fused"] = tmp_path / "fused.pt"  # this script before issue 30: its arguments, but the fused Heads' parameters
    fused = {"_encoder.0.weight": torch.zeros(32, 5), "_next.w1": torch.zeros(17, 128), "_Q.w1": torch.zeros(17, 128)}
    state = {"args": vars(T.resolve_defaults(tyro.cli(T.Args, args=TINY))), "model": fused, "target": fused}
    torch.save(
        {"script": "tdmpc_plsm.py", **state, "optim": {}, "rng": {}, "global_step": 800, "plan_std": 0.5}, files["fused"]
    )
    return files


@pytest.mark.slow
def test_every_file_read_fails_with_one_line(run_script, tmp_path):
    """--checkpoint and --resume on other scripts' files, a directory and an empty file: one line naming the flag, the
    path and the problem, no traceback, and no run dir left behind."""
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    cases = {**foreign_checkpoints(tmp_path), "directory": tmp_path, "empty": empty}
    older = "not a checkpoint of this version of tdmpc_plsm.py (made by another script or an older version)"
    problems = {
        "directory": "cannot read it (Is a directory)",
        "empty": "corrupt, or not a checkpoint (EOFError)",
        "older": older,
        "fused": older,
    }
    for name, path in cases.items():
        problem = problems.get(name, f"made by {name}, not tdmpc_plsm.py")
        line = bad_run(run_script, tmp_path, "--eval-only", "--checkpoint", str(path), "--run-dir", str(tmp_path / "e"))
        assert line.startswith(f"tdmpc_plsm.py: error: --checkpoint {path}: {problem}"), line
        if path.is_file():
            run_dir = tmp_path / f"resume_{name}"
            run_dir.mkdir()
            (run_dir / "checkpoint.pt").write_bytes(path.read_bytes())
            line = bad_run(run_script, tmp_path, *TINY, "--resume", "--run-dir", str(run_dir))
            assert line.startswith(f"tdmpc_plsm.py: error: --resume {run_dir / 'checkpoint.pt'}: {problem}"), line
            assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoint.pt"]  # no TensorBoard file either
    assert not (tmp_path / "e").exists()


@pytest.mark.slow
def test_smoke_baseline_save_model_and_eval_only(run_script, tmp_path):
    run_dir = tmp_path / "baseline"
    run_script("tdmpc_plsm.py", *TINY, "--no-plsm", "--save-model", "--run-dir", str(run_dir))
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["plsm"] is False and len(s["eval_curve"]) == 2
    scalars = read_scalars(run_dir)
    assert "losses/plsm_reg" not in scalars and "stats/h_norm" not in scalars and "losses/consistency_loss" in scalars
    ckpt = torch.load(run_dir / "model.pt", weights_only=True)
    assert not any(k.startswith("_query") for k in ckpt["model"])  # TD-MPC's absolute dynamics: no PLSM query network
    env = {"OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "EGL_PLATFORM": "surfaceless", "GALLIUM_DRIVER": "llvmpipe"}
    eval_dir = tmp_path / "eval"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tdmpc_plsm.py"),
            "--eval-only",
            "--checkpoint",
            str(run_dir / "model.pt"),
            "--eval-episodes",
            "2",
            "--episode-length",
            "160",
            "--capture-video",
            "--run-dir",
            str(eval_dir),
        ],
        cwd=ROOT,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    e = json.loads((eval_dir / "summary.json").read_text())
    mean, std = e["eval_return_mean"], e["eval_return_std"]
    assert f"eval global_step=3200: return {mean:.1f} +- {std:.1f} over 2 episodes" in proc.stdout.splitlines()
    assert e["plsm"] is False and e["global_step"] == 3200 and len(e["eval_returns"]) == 2
    assert e["args"]["latent_dim"] == 16  # the model's shape came from the checkpoint, and so did the planner's settings
    assert (e["args"]["num_samples"], e["args"]["num_elites"], e["args"]["iterations"]) == (32, 8, 2)
    assert e["args"]["episode_length"] == 160 and e["args"]["eval_episodes"] == 2  # run control from the command line
    assert (eval_dir / "videos" / "eval_3200.mp4").stat().st_size > 1000


@pytest.mark.slow
def test_progress_lines_in_every_long_phase(run_script, tmp_path):
    """The end-of-seeding updates (5000 at the defaults, about 25 minutes on 2 cores), the planned episodes and the
    evaluation each print progress lines with an ETA; --progress-interval 0 prints them all."""
    flags = [*TINY, "--total-timesteps", "1200", "--eval-freq", "1200", "--progress-interval", "0"]
    out = run_script("tdmpc_plsm.py", *flags, "--run-dir", str(tmp_path / "run")).stdout.splitlines()
    seeding = [line for line in out if line.startswith("seeding updates ")]
    assert len(seeding) == 800 // 8 and seeding[-1].startswith("seeding updates 100/100 at global_step=800, ")
    # every phase's first line has the whole run's ETA beside its own: from the measured update time while seeding
    assert all(re.search(r"updates/s, ETA \d+:\d\d:\d\d for these updates, run ETA \d+:\d\d:\d\d$", line) for line in seeding)
    random = [line for line in out if re.match(r"global_step=\d+, SPS=\d+, seeding ETA ", line)]
    assert random and all(re.search(r", seeding ETA (\d+:\d\d:\d\d|\?), run ETA \?$", line) for line in random)
    assert any(line.startswith("updates 50/50 at global_step=1200") for line in out)  # one update per agent step
    evals = r"  eval episode 1/1, env step \d+/400, eval ETA \d+:\d\d:\d\d, run ETA \d+:\d\d:\d\d$"
    assert any(re.match(evals, line) for line in out)
    final = [line for line in out if line.startswith("global_step=1200, episodic_return=")]
    assert len(final) == 1 and re.search(r", run ETA 0:00:00$", final[0])
    assert not any("nan" in line for line in out)


def test_bf16_keeps_the_loss_and_fp32_state():
    """--bf16 autocasts the matmuls only: the total loss on a fixed batch moves by < 1%, and the master weights, the
    gradients and Adam's state stay fp32."""
    args = tiny_args(mlp_dim=64, latent_dim=16)
    torch.manual_seed(0)
    model = T.TOLD(5, 1, args)
    target = copy.deepcopy(model).requires_grad_(False)
    buf = filled_buffer(ep_len=10, episodes=3, capacity=3, horizon=3)
    torch.manual_seed(3)
    batch = buf.sample(16)
    losses = {}
    for bf16 in (False, True):
        torch.manual_seed(4)
        with T.autocast(replace(args, bf16=bf16), torch.device("cpu")):
            weighted, priority, stats, zs, terms = T.model_loss(model, target, batch, replace(args, bf16=bf16))
        assert all(t.dtype == torch.float32 for t in (weighted, priority, zs, *terms.values()))
        losses[bf16] = weighted
    assert abs(losses[True] / losses[False] - 1) < 0.01, (losses[True].item(), losses[False].item())
    assert losses[True] != losses[False]  # the matmuls did run in bfloat16
    bf_args = replace(args, bf16=True)
    optim, pi_optim = T.make_optimizers(model, bf_args)
    stats = T.update(model, target, optim, pi_optim, buf, bf_args, 0)
    assert torch.isfinite(stats["total_loss"]) and stats["total_loss"].dtype == torch.float32
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in model.parameters() if p.grad is not None)
    for opt in (optim, pi_optim):
        assert all(v.dtype == torch.float32 for state in opt.state.values() for k, v in state.items() if k != "step")
    action, mean, plan_stats = T.plan(model, torch.randn(5), None, 3, 0.5, bf_args, True)
    assert action.dtype == mean.dtype == plan_stats["plan_elite_value"].dtype == torch.float32


def test_a_run_that_will_not_fit_stops_before_anything_is_built(monkeypatch):
    """The parameters (with gradients, Adam and the target) and the replay buffer against the machine's memory (here
    made 4 GiB), counted on the meta device: no memory, and no random draw."""
    monkeypatch.setattr(T.os, "sysconf", {"SC_PAGE_SIZE": 4096, "SC_PHYS_PAGES": 2**20}.get)
    state = torch.get_rng_state()
    T.check_memory(T.resolve_defaults(T.Args(env="cartpole-swingup")), 5, 1, torch.device("cpu"))  # the defaults fit
    huge = T.resolve_defaults(T.Args(env="cartpole-swingup", total_timesteps=10**10, buffer_size=10**10))
    with pytest.raises(
        SystemExit, match=r"^tdmpc_plsm.py: error: the model and the replay buffer need 37.5 GiB, more than the 4.0"
    ):
        T.check_memory(huge, 5, 1, torch.device("cpu"))  # 1.25e9 agent steps of 8 floats
    assert torch.equal(state, torch.get_rng_state())
