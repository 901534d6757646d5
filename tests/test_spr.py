import copy
import dataclasses
import importlib
import importlib.util
import json
import math
import os
import random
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
from conftest import ROOT, check_machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import spr_plsm as S

# Breakout: seed 1's first random episode ends at step 133, before learning starts at 140, so every run logs one
# episode; it also has lives, so life-loss terminals are exercised. One update at batch 8 takes about 0.1 s.
TINY = ["--env", "Breakout", "--total-timesteps", "180", "--learning-starts", "140", "--buffer-size", "250", "--batch-size",
        "8", "--eval-episodes", "2", "--eval-envs", "2", "--eval-max-steps", "60", "--log-freq", "20"]  # fmt: skip


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """The CI box has 2 shared cores: torch's second thread mostly waits on them and makes each update ~5x slower."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def read_scalars(run_dir):
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def check_summary(run_dir, plsm, env="Breakout"):
    """Assert the CONVENTIONS keys and value ranges of a run's summary.json, and return it."""
    s = json.loads((run_dir / "summary.json").read_text())
    for key in (
        "script",
        "env",
        "seed",
        "plsm",
        "beta",
        "global_step",
        "wall_time_s",
        "sps",
        "args",
        "eval_return_mean",
        "eval_return_std",
        "eval_returns",
        "eval_curve",
        "eval_truncated",
        "human_normalized_score",
    ):
        assert key in s, key
    assert s["script"] == "spr_plsm.py" and s["env"] == env and s["plsm"] is plsm
    assert len(s["eval_returns"]) == s["args"]["eval_episodes"] and s["eval_curve"][-1] == [
        s["global_step"],
        s["eval_return_mean"],
    ]
    assert 0 <= s["eval_truncated"] <= len(s["eval_returns"])
    if s["eval_truncated"]:  # episodes cut below the protocol's 27k steps: no HNS
        assert s["human_normalized_score"] is None
    else:
        assert math.isclose(s["human_normalized_score"], S.human_normalized_score(env, s["eval_return_mean"]))
    check_machine(s)
    return s


# ---------------------------------------------------------------- units
def test_c51_projection_by_hand():
    support = torch.linspace(-2, 2, 5)  # atoms -2 -1 0 1 2, spacing 1
    next_p = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0], [0.2, 0.2, 0.2, 0.2, 0.2]])
    returns, done_n = torch.tensor([0.5, 0.0, 1.3]), torch.tensor([0.0, 0.0, 1.0])
    got = S.project_distribution(next_p, returns, done_n, 0.5, support)
    # row 0: 0.5 + 0.5 * 0 = 0.5 -> half on atom 0, half on atom 1
    # row 1: 0 + 0.5 * 2 = 1 -> all on atom 1
    # row 2: terminal, 1.3 for every atom -> 0.7 on atom 1, 0.3 on atom 2
    want = torch.tensor([[0, 0, 0.5, 0.5, 0], [0, 0, 0, 1.0, 0], [0, 0, 0, 0.7, 0.3]])
    torch.testing.assert_close(got, want)
    clipped = S.project_distribution(torch.tensor([[0, 0, 0, 0, 1.0]]), torch.tensor([5.0]), torch.tensor([0.0]), 0.9, support)
    torch.testing.assert_close(clipped, torch.tensor([[0, 0, 0, 0, 1.0]]))  # beyond v_max: clamped to the last atom


def test_noisy_linear_resamples_only_on_reset():
    torch.manual_seed(0)
    layer = S.NoisyLinear(6, 3, std_init=0.5)
    x = torch.randn(4, 6)
    a, b = layer(x), layer(x)
    torch.testing.assert_close(a, b)  # the noise is fixed between resets
    eps = layer.weight_epsilon.clone()
    layer.reset_noise()
    assert not torch.equal(eps, layer.weight_epsilon) and not torch.allclose(layer(x), a)
    torch.testing.assert_close(
        layer.weight_epsilon, torch.outer(layer.bias_epsilon, layer.weight_epsilon[0] / layer.bias_epsilon[0])
    )
    torch.testing.assert_close(layer(x, noise=False), x @ layer.weight_mu.T + layer.bias_mu)  # eval: the means alone
    assert torch.allclose(layer.weight_sigma, torch.full((3, 6), 0.5 / math.sqrt(6)))


def test_shift_augmentation_keeps_shape_and_values():
    torch.manual_seed(0)
    x = torch.randint(1, 256, (5, 4, 84, 84), dtype=torch.uint8)
    out = S.augment(x)
    assert out.shape == (5, 4, 84, 84) and out.dtype == torch.float32
    padded = torch.nn.functional.pad(x.float() / 255, (4, 4, 4, 4), mode="replicate")
    crops = padded.unfold(2, 84, 1).unfold(3, 84, 1)  # [N, C, 9, 9, 84, 84]: every shift of the padded image
    ratio = out[:, :, None, None] / crops.permute(0, 1, 2, 3, 4, 5)
    spread = (ratio.amax((1, 4, 5)) - ratio.amin((1, 4, 5))).flatten(1)  # [N, 81]: 0 where out = scale * crop
    assert ((spread < 1e-5).sum(1) == 1).all()  # exactly one shift of the replicate-padded image per sample ...
    scale = ratio.flatten(2, 3)[torch.arange(5), :, spread.argmin(1)].mean((1, 2, 3))
    assert ((scale >= 0.9 - 1e-6) & (scale <= 1.1 + 1e-6)).all()  # ... times one intensity 1 + 0.05 clip(N(0,1), -2, 2)


def test_spr_loss_is_zero_for_identical_features_and_scale_free():
    pred = torch.randn(4, 5, 512)
    torch.testing.assert_close(S.spr_loss(pred, pred.clone()), torch.zeros(4, 5))
    torch.testing.assert_close(S.spr_loss(pred, 3 * pred), torch.zeros(4, 5), atol=1e-6, rtol=0)
    torch.testing.assert_close(S.spr_loss(pred, -pred), torch.full((4, 5), 4.0))  # 2 - 2cos with cos = -1


def make_batch(num_actions=4, B=3, K=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randint(0, 256, (B, K + 1, 4, 84, 84), generator=g, dtype=torch.uint8),
        "next_obs": torch.randint(0, 256, (B, 4, 84, 84), generator=g, dtype=torch.uint8),
        "actions": torch.randint(0, num_actions, (B, K + 1), generator=g),
        "returns": torch.rand(B, generator=g),
        "done_n": torch.zeros(B),
        "dones": torch.zeros(B, K + 1),
        "weights": torch.rand(B, generator=g) + 0.5,
    }


@pytest.mark.parametrize("plsm", [True, False])
def test_plsm_term_present_only_with_the_flag(plsm):
    torch.manual_seed(0)
    args = S.Args(plsm=plsm, beta=0.7, hidden_size=32)
    model = S.SPRModel(4, args)
    support = torch.linspace(-10, 10, 51)
    batch = make_batch()
    terms, stats, per_step, kl = S.compute_losses(model, model.qnet, model.qnet, batch, args, support)
    assert sorted(terms) == (["plsm_reg", "spr", "td"] if plsm else ["spr", "td"])
    assert ("h_norm" in stats) is plsm and len(per_step) == 5 and kl.shape == (3,) and (kl > 0).all()
    assert model.transition.plsm is plsm and (model.transition.query is not None) is plsm
    if plsm:  # beta * mean over (C, 7, 7) and K of h^2, IS-weighted over the batch
        z = model.qnet.latent(torch.rand(3, 4, 84, 84))
        _, h = S.rollout(model.transition, z, batch["actions"][:, :5])
        assert h.shape == (3, 5, args.query_channels, 7, 7)
        torch.manual_seed(1)
        terms, *_ = S.compute_losses(model, model.qnet, model.qnet, batch, args, support)
        torch.manual_seed(1)
        x = S.augment(torch.cat([batch["obs"][:, 0], batch["next_obs"], batch["next_obs"], batch["obs"][:, 1:].flatten(0, 1)]))
        _, h = S.rollout(model.transition, model.qnet.latent(x[:3]), batch["actions"][:, :5])
        want = 0.7 * (h.pow(2).mean((2, 3, 4)).mean(1) * batch["weights"]).mean()
        torch.testing.assert_close(terms["plsm_reg"], want)


def test_spr_loss_masked_after_a_done():
    torch.manual_seed(0)
    args = S.Args(plsm=False, hidden_size=32)
    model = S.SPRModel(4, args)
    batch = make_batch()
    batch["dones"][:, 0] = 1  # every episode ends at t: nothing after it is predicted (the reference cumsum mask)
    terms, _, per_step, _ = S.compute_losses(model, model.qnet, model.qnet, batch, args, torch.linspace(-10, 10, 51))
    assert terms["spr"] == 0 and all(v == 0 for v in per_step.values())


def test_transition_residual_form():
    torch.manual_seed(0)
    z = S.renormalize(torch.rand(2, 64, 7, 7))
    a = torch.tensor([0, 3])
    plsm = S.TransitionModel(4, plsm=True, query_channels=16)
    assert plsm.query[0].in_channels == 64 + 4 and plsm.network[0].in_channels == 16 + 4  # h = f(z, a); d(h, a)
    torch.nn.init.zeros_(plsm.network[-1].weight)
    torch.nn.init.zeros_(plsm.network[-1].bias)
    z_next, h = plsm(z, a)
    torch.testing.assert_close(z_next, z)  # d = 0: z' = renorm(relu(z + 0)) = z, so the model is residual
    assert h.shape == (2, 16, 7, 7)
    base = S.TransitionModel(4, plsm=False, query_channels=16)
    assert base.query is None and base.network[0].in_channels == 64 + 4
    torch.nn.init.zeros_(base.network[-1].weight)
    with torch.no_grad():
        base.network[-1].bias.copy_(torch.arange(64.0))
    z_next, h = base(z, a)
    z_other, _ = base(S.renormalize(torch.rand(2, 64, 7, 7)), a)
    assert h is None and torch.equal(z_next, z_other)  # SPR: non-residual, z' = T(z, a) forgets z when T ignores it
    onehot_only = S.TransitionModel(4, plsm=False, query_channels=16)
    z1, _ = onehot_only(z, torch.tensor([0, 0]))
    z2, _ = onehot_only(z, torch.tensor([1, 1]))
    assert not torch.allclose(z1, z2)  # the action plane reaches the output


def test_bf16_keeps_the_loss_and_fp32_state():
    """--bf16 autocasts the convolutions and matmuls only: the total loss on a fixed batch moves by < 1% (and does move:
    the matmuls ran in bfloat16), every loss term, priority and latent stays fp32, and after an update the master
    weights, their gradients and Adam's state are fp32."""
    torch.manual_seed(0)
    args = S.Args(plsm=True, hidden_size=32, batch_size=4)
    model = S.SPRModel(4, args)
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    support, cpu = torch.linspace(-10, 10, 51), torch.device("cpu")
    batch = make_batch(B=4)
    totals = {}
    for bf16 in (False, True):
        torch.manual_seed(1)  # the same augmentation draws
        with S.autocast(dataclasses.replace(args, bf16=bf16), cpu):
            assert S.augment(batch["next_obs"]).dtype == (torch.bfloat16 if bf16 else torch.float32)
            torch.manual_seed(1)
            terms, stats, per_step, kl = S.compute_losses(model, target_q, spr_target, batch, args, support)
            q = S.q_values(model.qnet(torch.rand(2, 4, 84, 84)), support)
        assert all(t.dtype == torch.float32 for t in (*terms.values(), *stats.values(), *per_step.values(), kl, q))
        totals[bf16] = sum(terms.values())
    assert abs(totals[True] / totals[False] - 1) < 0.01, (totals[True].item(), totals[False].item())
    assert totals[True] != totals[False]
    bf_args = dataclasses.replace(args, bf16=True)
    q_pairs, spr_pairs = S.target_pairs(model, target_q, spr_target)
    learner = {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, eps=1.5e-4, fused=True)
    np_batch = {"idx": np.arange(4), **{k: v.numpy() for k, v in batch.items()}}
    priorities, values = S.update(model, learner, optimizer, np_batch, bf_args, support, cpu)
    assert priorities.dtype == np.float32 and np.isfinite(priorities).all() and math.isfinite(values["total"])
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in model.parameters())
    assert all(v.dtype == torch.float32 for st in optimizer.state.values() for k, v in st.items() if k != "step")
    assert len(optimizer.state) == len(list(model.parameters()))  # Adam stepped every parameter


def test_human_normalized_score_and_game_names():
    assert len(S.GAMES) == 26
    assert S.GAMES["Pong"] == (-20.7, 14.6) and S.GAMES["UpNDown"] == (533.4, 11693.2)
    assert S.human_normalized_score("Pong", 14.6) == pytest.approx(1.0)
    assert S.human_normalized_score("Pong", -20.7) == pytest.approx(0.0)
    assert S.human_normalized_score("Boxing", 35.7) == pytest.approx((35.7 - 0.1) / 12.0)
    # the fact sheet's SPR (rliable) mean HNS over the 26 games
    rliable = {"Alien": 841.9, "Amidar": 179.7, "Assault": 565.6, "Asterix": 962.5, "BankHeist": 345.4, "BattleZone": 14834.1,
               "Boxing": 35.7, "Breakout": 19.6, "ChopperCommand": 946.3, "CrazyClimber": 36700.5, "DemonAttack": 517.6,
               "Freeway": 19.3, "Frostbite": 1170.7, "Gopher": 660.6, "Hero": 5858.6, "Jamesbond": 366.5, "Kangaroo": 3617.4,
               "Krull": 3681.6, "KungFuMaster": 14783.2, "MsPacman": 1318.4, "Pong": -5.4, "PrivateEye": 86.0, "Qbert": 866.3,
               "RoadRunner": 12213.1, "Seaquest": 558.1, "UpNDown": 10859.2}  # fmt: skip
    assert np.mean([S.human_normalized_score(g, v) for g, v in rliable.items()]) == pytest.approx(0.616, abs=5e-4)
    assert S.game_name("pong") == S.game_name("ALE/Pong-v5") == "Pong" and S.game_name("Atlantis") is None


def test_evaluation_counts_the_episodes_cut_at_eval_max_steps():
    """An episode still playing at --eval-max-steps is cut (ALE itself ends every game at the protocol's 27k steps):
    evaluate counts them, the printed line says so, and __main__ gives no HNS unless the count is 0."""
    torch.manual_seed(0)
    args = S.Args(hidden_size=32, eval_epsilon=1.0)  # random play: this Breakout game ends after a few hundred steps
    qnet, support, cpu = S.QNetwork(4, args), torch.linspace(-10, 10, 51), torch.device("cpu")
    short, threads = dataclasses.replace(args, eval_max_steps=30), torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 forward passes: a second thread only waits on the shared cores
    try:
        assert S.evaluate(qnet, "Breakout", short, 1, support, cpu)[1] == 1
        returns, cut = S.evaluate(qnet, "Breakout", dataclasses.replace(args, eval_max_steps=5000), 1, support, cpu)
    finally:
        torch.set_num_threads(threads)
    assert cut == 0 and len(returns) == 1
    assert S.eval_line(180, [1.0, 3.0], 1, short) == (
        "eval global_step=180: return 2.0 +- 1.0 over 2 episodes (1 of 2 episodes cut at --eval-max-steps 30)"
    )
    assert S.eval_line(180, [1.0, 3.0], 0, args) == "eval global_step=180: return 2.0 +- 1.0 over 2 episodes"


def test_replay_n_step_returns_stacks_and_priorities():
    np.random.seed(0)
    buf = S.ReplayBuffer(40, alpha=0.5)
    life = 0
    for t in range(30):  # a life loss (done) after step 12
        buf.add(np.full((84, 84), t, np.uint8), life, t % 3, 1.0 if t % 2 else 0.0, float(t == 12))
        life = 0 if t == 12 else life + 1
    gamma, n = 0.5, 4
    valid = buf.valid_mask(n, 2)  # rlpyt's tree: not slots 0..2, nor the 1 + n + (K + 1) = 8 newest steps
    assert not valid[:3].any() and valid[3:22].all() and not valid[22:].any()
    buf.priorities[:] = 0
    buf.priorities[[10, 20]] = [1.0, 4.0]  # p^alpha
    batch = buf.sample(2000, beta=0.5, n_step=n, jumps=2, gamma=gamma, n_step_done="any")
    assert set(batch["idx"]) == {10, 20} and abs((batch["idx"] == 20).mean() - 0.8) < 0.05
    w = dict(zip(batch["idx"], batch["weights"]))
    assert w[10] == pytest.approx(1.0)  # (1 / (p + 1e-5))^beta / max, SPR's 1e-5
    assert w[20] == pytest.approx(((1 + 1e-5) / (4 + 1e-5)) ** 0.5, rel=1e-9)
    i10, i20 = np.flatnonzero(batch["idx"] == 10)[0], np.flatnonzero(batch["idx"] == 20)[0]
    # t=10: r10=0, r11=1, r12=0 (done at 12: cut after it) -> 0.5; done within n
    assert batch["returns"][i10] == pytest.approx(0 + 0.5 * 1 + 0.25 * 0) and batch["done_n"][i10] == 1
    assert batch["returns"][i20] == pytest.approx(0 + 0.5 + 0 + 0.125) and batch["done_n"][i20] == 0
    np.testing.assert_array_equal(batch["obs"][i20, 0, :, 0, 0], [17, 18, 19, 20])  # stacked frames, oldest first
    np.testing.assert_array_equal(batch["obs"][i10, 2, :, 0, 0], [9, 10, 11, 12])
    assert list(batch["next_obs"][i10, :, 0, 0]) == [0, 0, 13, 14]  # obs 14 after the life lost at 12: zeros before 13
    ref = buf.batch(np.array([10, 20]), n_step=n, jumps=2, gamma=gamma)  # the default: SPR's runs
    assert ref["done_n"].tolist() == [0, 0] and ref["returns"].tolist() == [batch["returns"][i10], batch["returns"][i20]]
    assert list(ref["next_obs"][0, :, 0, 0]) == [9, 10, 11, 12]  # done at t+2 <= K: the bootstrap obs is s_12
    np.testing.assert_array_equal(batch["actions"][i20], [20 % 3, 21 % 3, 22 % 3])
    buf.update_priorities(np.array([10]), np.array([9.0]))
    assert buf.priorities[10] == pytest.approx(3.0)  # stored as p^alpha
    buf.update_priorities(np.array([10, 20, 10]), np.array([16.0, 4.0, 25.0]))  # index 10 drawn twice
    assert buf.priorities[10] == pytest.approx(4.0) and buf.priorities[20] == pytest.approx(2.0)  # the first one kept


def life_loss_stream(dones_at, length: int) -> S.ReplayBuffer:
    """Frame value = step, reward 1 at every step, a done (life loss) after each step in dones_at; the frame stack's
    position in its life as the training loop keeps it."""
    buf, pos = S.ReplayBuffer(length + 8, alpha=0.5), 0
    for t in range(length):
        buf.add(np.full((84, 84), t, np.uint8), pos, t % 4, 1.0, float(t in dones_at))
        pos = 0 if t in dones_at else pos + 1
    return buf


def test_n_step_done_reference_and_any_on_a_stream_with_life_losses():
    n, K, gamma = 10, 5, 0.9
    buf = life_loss_stream(set(range(19, 240, 20)), 240)  # a life lost every 20 steps: at most one done per window
    firsts = list(range(10))  # index t with its first done at t + j: t = 19 + 20 j - j
    idx = np.array([19 + 20 * j - j for j in firsts] + [200, 220])  # and two windows t..t+9 without a done
    ref, any_ = buf.batch(idx, n, K, gamma), buf.batch(idx, n, K, gamma, "any")
    np.testing.assert_array_equal(ref["done_n"], [1] + [0] * 11)  # d_t only (rlpyt's stored done_n at SPR's pin)
    np.testing.assert_array_equal(any_["done_n"], [1] * 10 + [0, 0])  # any(d_t..d_{t+9})
    for i, (t, j) in enumerate(zip(idx, firsts + [None, None])):
        want = sum(gamma**k for k in range(n if j is None else j + 1))  # cut after the first done, its reward kept
        assert ref["returns"][i] == pytest.approx(want) and any_["returns"][i] == pytest.approx(want)
        frames = list(range(t + n - 3, t + n + 1))  # s_{t+10}: the next life's when the done was at t+6..t+9
        np.testing.assert_array_equal(any_["next_obs"][i, :, 0, 0], [f if j is None or f > t + j else 0 for f in frames])
        if j is not None and j <= K:  # sanitize_batch's copy: the obs at the first done, s_{t+j}, the old life's last
            np.testing.assert_array_equal(ref["next_obs"][i, :, 0, 0], range(t + j - 3, t + j + 1))
        else:
            np.testing.assert_array_equal(ref["next_obs"][i], any_["next_obs"][i])
    two = life_loss_stream({102, 107, 156, 158}, 200).batch(np.array([100, 150]), n, K, gamma)  # two dones per window
    np.testing.assert_array_equal(two["next_obs"][:, :, 0, 0], [[99, 100, 101, 102], [0, 0, 159, 160]])
    np.testing.assert_array_equal(two["done_n"], [0, 0])
    assert two["returns"].tolist() == pytest.approx([1 + gamma + gamma**2, sum(gamma**k for k in range(7))])


def sanitized_reference(buf, t: int, n: int, K: int, gamma: float):
    """One sample as rlpyt at SPR's pin and SPR's sanitize_batch build it, written out as loops: the n-step return
    cut at the first done, done_n = d_t, then every obs after the first done in d_t..d_{t+K} replaced by that one."""
    all_obs = [buf.stacks(np.array([t + i]))[0] for i in range(K + 1 + n)]
    ret, cut = 0.0, False
    for k in range(n):
        if not cut:
            ret += gamma**k * buf.rewards[t + k]
        cut = cut or bool(buf.dones[t + k])
    for ind in range(K + 1):
        if buf.dones[t + ind]:
            all_obs[ind + 1 :] = [all_obs[ind]] * (len(all_obs) - ind - 1)
            break
    return ret, buf.dones[t], all_obs[n]


@pytest.mark.parametrize("n,K", [(10, 5), (3, 5)])
def test_n_step_done_reference_equals_a_literal_sanitize_batch(n, K):
    rng = np.random.default_rng(0)
    dones_at = set(np.flatnonzero(rng.random(200) < 0.15).tolist())
    buf = life_loss_stream(dones_at, 200)
    buf.rewards[:200] = rng.choice([-1.0, 0.0, 1.0], 200)
    idx = np.arange(200 - K - n - 1)
    got, gamma = buf.batch(idx, n, K, 0.99), 0.99
    for i, t in enumerate(idx):
        ret, done_n, boot = sanitized_reference(buf, t, n, K, gamma)
        assert got["returns"][i] == pytest.approx(ret, abs=1e-6) and got["done_n"][i] == done_n, t
        np.testing.assert_array_equal(got["next_obs"][i], boot, err_msg=str(t))
    any_ = buf.batch(idx, n, K, gamma, "any")
    np.testing.assert_array_equal(any_["done_n"], [buf.dones[t : t + n].any() for t in idx])
    np.testing.assert_array_equal(any_["returns"], got["returns"])
    differ = (got["done_n"] == 0) & (any_["done_n"] == 1)
    assert 0.2 < differ.mean() < 0.8  # the stream exercises the difference


def test_n_step_done_changes_only_the_targets_it_should():
    """Same weights, noise and augmentation: the KL priorities agree where both rules agree, differ elsewhere."""
    torch.manual_seed(0)
    args = S.Args(hidden_size=32)
    model = S.SPRModel(4, args)
    buf = life_loss_stream(set(range(19, 240, 20)), 240)
    idx = np.array([19 + 20 * j - j for j in range(10)] + [200, 220])
    kls = []
    for rule in ("reference", "any"):
        batch = {
            k: torch.from_numpy(v).float() if v.dtype != np.uint8 and k != "actions" else torch.from_numpy(v)
            for k, v in buf.batch(idx, args.n_step, args.jumps, args.gamma, rule).items()
            if k != "idx"
        }
        batch["weights"] = torch.ones(len(idx))
        torch.manual_seed(1)
        model.qnet.head.reset_noise()
        kls.append(S.compute_losses(model, model.qnet, model.qnet, batch, args, torch.linspace(-10, 10, 51))[3])
    same = torch.isclose(kls[0], kls[1], rtol=1e-5, atol=0)
    assert same.tolist() == [True] + [False] * 9 + [True, True]  # d_t = 1 or no done: the same target
    assert S.Args().n_step_done == "reference"


def test_replay_wraps_around():
    buf = S.ReplayBuffer(10, alpha=0.5)
    for t in range(23):
        buf.add(np.full((84, 84), t, np.uint8), t, 0, 0.0, 0.0)
    assert buf.size == 10 and buf.cursor == 3
    valid = np.flatnonzero(buf.valid_mask(1, 0))  # logical 3..6 (not the 3 oldest, nor the 3 newest) -> steps 16..19
    assert sorted(valid) == [6, 7, 8, 9]
    np.testing.assert_array_equal(buf.stacks(np.array([0]))[0, :, 0, 0], [17, 18, 19, 20])


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    "overrides,message",
    [
        (dict(env="Atlantis"), "--env Atlantis is not an Atari 100k game (every choice: python spr_plsm.py --help, docs/"),
        (dict(env="pongg"), "--env pongg is not an Atari 100k game; did you mean Pong? (every choice: "),  # issue 29
        (dict(env="ms-pacman"), "--env ms-pacman is not an Atari 100k game; did you mean MsPacman?"),
        (dict(env="frostbyte"), "did you mean Frostbite?"),
        (dict(beta=-1.0), "--beta must be a finite number in [0, inf), got -1.0"),
        (dict(batch_size=0), "--batch-size must be an integer in [1, inf), got 0"),
        (dict(batch_size=-4), "--batch-size must be an integer in [1, inf), got -4"),
        (dict(total_timesteps=0), "--total-timesteps must be an integer in [1, inf)"),
        (dict(total_timesteps=-5), "--total-timesteps must be an integer in [1, inf)"),
        (dict(learning_starts=-1), "--learning-starts must be an integer in [0, inf)"),
        (dict(eval_episodes=0), "--eval-episodes must be an integer in [1, inf)"),
        # issue 29: the smallest valid value of the flag passed, not a derived quantity's
        (dict(buffer_size=10), "--buffer-size must be at least 2000 (the replay must hold the --learning-starts 2000 steps"),
        (dict(total_timesteps=1), "--total-timesteps must be at least 2000 (the replay must hold the --learning-starts 2000"),
        (dict(buffer_size=8, learning_starts=0), "--buffer-size must be at least 21 (--n-step + --jumps + 6, the replay's"),
        (dict(total_timesteps=15, learning_starts=0), "--total-timesteps must be at least 21 (--n-step + --jumps + 6"),
        (dict(learning_starts=200_000), "200000 steps before the first update; or --learning-starts at most 100000), got"),
        (dict(v_min=10.0), "C51 needs --v-min < --v-max"),
        (dict(gamma=1.5), "--gamma must be a finite number in (0, 1], got 1.5"),
        (dict(checkpoint_freq=-1), "--checkpoint-freq must be an integer in [0, inf)"),
        (dict(eval_only=True), "--eval-only needs --checkpoint pointing to a model.pt or checkpoint.pt"),
        (dict(checkpoint="runs/x/model.pt"), "--checkpoint is read only with --eval-only (to continue a run: --resume"),
        (dict(resume=True, run_dir="/no/such/run"), "--resume needs --run-dir holding a checkpoint.pt"),
        (dict(resume=True), "--resume needs --run-dir holding a checkpoint.pt"),
        # issue 16's table: each was accepted and stopped only at the first update (step 2000), or a numpy traceback
        (dict(seed=-1), "--seed must be an integer in [0, 4294967295], got -1"),
        (dict(seed=2**32), "--seed must be an integer in [0, 4294967295], got 4294967296"),
        (dict(adam_eps=NAN), "--adam-eps must be a finite number in (0, inf), got nan"),
        (dict(learning_rate=NAN), "--learning-rate must be a finite number in (0, inf), got nan"),
        (dict(beta=NAN), "--beta must be a finite number in [0, inf), got nan"),
        (dict(beta=INF), "--beta must be a finite number in [0, inf), got inf"),
        (dict(v_min=NAN), "--v-min must be a finite number in (-inf, inf), got nan"),
        (dict(noisy_std=NAN), "--noisy-std must be a finite number in [0, inf), got nan"),
        # cross-field checks, and ranges the old checks did not have
        (dict(v_min=-1e308, v_max=1e308), "C51 needs --v-min < --v-max, a finite span apart"),  # delta_z would be inf
        (dict(buffer_size=1000), "--buffer-size must be at least 2000 (the replay must hold the --learning-starts 2000"),
        (dict(total_timesteps=1500), "--total-timesteps must be at least 2000 (the replay must hold the --learning"),
        (dict(total_timesteps=10**13, buffer_size=10**13), "training needs about 65946951.6 GiB (the replay buffer of 1"),
        (dict(total_timesteps=10**13, buffer_size=10**13), "steps 65946951.5, the model with Adam and its targets 0.1), more"),
        (dict(hidden_size=10**6), "GiB (the replay buffer of 100000 steps 0.7, the model with Adam and its targets 59982.4)"),
        (dict(clip_grad_norm=0.0), "--clip-grad-norm must be a finite number in (0, inf), got 0.0"),  # zero gradients
        (dict(pri_alpha=1.5), "--pri-alpha must be a finite number in [0, 1], got 1.5"),
        (dict(n_atoms=1), "--n-atoms must be an integer in [2, inf), got 1"),
        (dict(jumps=0), "--jumps must be an integer in [1, inf), got 0"),
        (dict(progress_interval=-1.0), "--progress-interval must be a finite number in [0, inf), got -1.0"),
    ],
)
def test_bad_input_gives_one_clear_line(overrides, message):
    with pytest.raises(SystemExit) as err:
        S.check_args(S.Args(**overrides))
    text = str(err.value)
    assert text.startswith("spr_plsm.py: error: ") and message in text and "\n" not in text


def test_every_range_problem_in_one_line_before_the_other_checks():
    with pytest.raises(SystemExit) as err:
        S.check_args(S.Args(seed=-1, beta=INF, env="Atlantis"))
    assert str(err.value) == (
        "spr_plsm.py: error: --seed must be an integer in [0, 4294967295], got -1; "
        "--beta must be a finite number in [0, inf), got inf"
    )


@pytest.mark.slow
def test_bad_env_and_run_dir_from_the_command_line(run_script, tmp_path):
    proc = run_script("spr_plsm.py", "--env", "pacman", check=False, timeout=60)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and last.endswith("docs/spr_plsm.md#usage)")
    assert last.startswith("spr_plsm.py: error: --env pacman is not an Atari 100k game; did you mean MsPacman?")
    (tmp_path / "file").write_text("")
    proc = run_script("spr_plsm.py", "--run-dir", str(tmp_path / "file" / "run"), check=False, timeout=60)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().endswith(f"--run-dir {tmp_path / 'file' / 'run'}: cannot write to it (Not a directory)")


# ---------------------------------------------------------------- files (issue 29)
MODEL_KEYS = ("args", "model", "num_actions", "global_step")  # what --eval-only and --resume read
STATE_KEYS = ("args", "model", "optimizer", "rng", "env", "global_step")
OTHER_SCRIPTS = ("cwm_plsm.py", "tdmpc_plsm.py", "tdmpc2_plsm.py", "repo_plsm.py")
VERSION = "not a checkpoint of this version of spr_plsm.py (made by another script or an older version)"


def tiny_model_file(**changes) -> dict:
    """A model.pt of this script (hidden size 32, Breakout's 4 actions), with some entries changed."""
    args = dataclasses.asdict(S.Args(env="Breakout", hidden_size=32))
    torch.manual_seed(0)
    weights = S.SPRModel(4, S.Args(**args)).state_dict()
    return {"script": "spr_plsm.py", "args": args, "model": weights, "num_actions": 4, "global_step": 0, **changes}


@pytest.fixture(scope="module")
def checkpoint_files(tmp_path_factory) -> dict:
    """name -> (path, the end of the one line read_checkpoint must stop with): broken files, this script's older version
    and the other four scripts' files, shaped as theirs (with and without their "script" key)."""
    d = tmp_path_factory.mktemp("checkpoints")
    (d / "corrupt.pt").write_bytes(b"garbage")
    (d / "empty.pt").write_bytes(b"")
    (d / "folder.pt").mkdir()
    torch.save(tiny_model_file(), d / "whole.pt")
    (d / "truncated.pt").write_bytes((d / "whole.pt").read_bytes()[:100_000])  # copies cut short
    (d / "cut-short.pt").write_bytes((d / "whole.pt").read_bytes()[:5000])
    torch.save([1, 2], d / "list.pt")
    torch.save({"weights": torch.zeros(3)}, d / "dict.pt")
    ours = {k: 0 for k in (*MODEL_KEYS, *STATE_KEYS)}
    torch.save({**ours, "args": {k: v for k, v in dataclasses.asdict(S.Args()).items() if k != "bf16"}}, d / "older.pt")
    torch.save({**ours, "args": "Pong"}, d / "args-not-a-dict.pt")
    files = {
        "missing": (d / "missing.pt", "cannot read it (No such file or directory)"),
        "folder": (d / "folder.pt", "cannot read it (Is a directory)"),
        "corrupt": (d / "corrupt.pt", "corrupt, or not a checkpoint (UnpicklingError)"),
        "empty": (d / "empty.pt", "corrupt, or not a checkpoint (EOFError)"),
        "truncated": (d / "truncated.pt", "corrupt, or not a checkpoint (RuntimeError)"),
        "cut-short": (d / "cut-short.pt", "corrupt, or not a checkpoint (OSError)"),  # torch raises OSError EINVAL
        **{name: (d / f"{name}.pt", VERSION) for name in ("list", "dict", "older", "args-not-a-dict")},
    }
    for script in OTHER_SCRIPTS:  # every key this script reads, so only the script key or the args' names tell
        state = {**ours, "args": dataclasses.asdict(importlib.import_module(script[:-3]).Args())}
        torch.save({"script": script, **state}, d / f"{script}.pt")
        torch.save(state, d / f"{script}-unmarked.pt")  # made before the "script" key: caught by its args' names
        files[script] = (d / f"{script}.pt", f"made by {script}, not spr_plsm.py")
        files[f"{script}-unmarked"] = (d / f"{script}-unmarked.pt", VERSION)
    return files


@pytest.mark.parametrize("flag,keys", [("--checkpoint", MODEL_KEYS), ("--resume", STATE_KEYS)])
def test_every_bad_checkpoint_ends_in_one_line(checkpoint_files, flag, keys, request):
    """model.pt / checkpoint.pt files that are missing, folders, corrupt, empty, cut short, not dicts, an older
    version's, or another script's: one line naming the flag, the path and the problem; and a real checkpoint of
    another script where conftest.py makes them (the session fixture other_checkpoints)."""
    cases = dict(checkpoint_files)
    try:
        others = request.getfixturevalue("other_checkpoints")
    except pytest.FixtureLookupError:
        others = {}
    for i, path in enumerate(others.values() if isinstance(others, dict) else others):
        cases[f"real-{i}"] = (Path(path), None)
    for name, (path, problem) in cases.items():
        with pytest.raises(SystemExit) as err:
            S.read_checkpoint(path, flag, keys)
        text = str(err.value)
        assert text.startswith(f"spr_plsm.py: error: {flag} {path}: ") and "\n" not in text, (name, text)
        if problem is None:  # a real file of another script
            assert re.search(r": (made by \w+\.py, not spr_plsm.py|not a checkpoint of this version)", text), text
        else:
            assert text.endswith(problem), (name, text)
    assert S.read_checkpoint(checkpoint_files["truncated"][0].with_name("whole.pt"), flag, MODEL_KEYS)["num_actions"] == 4


@pytest.mark.parametrize(
    "changes,message",
    [
        (dict(model={"w": torch.zeros(3)}), "its weights do not fit the model its args describe (RuntimeError)"),
        (dict(num_actions=6), "has 6 actions, Breakout 4"),
        ("nan", "holds non-finite weights"),
    ],
)
def test_eval_only_weights_that_do_not_fit_end_in_one_line(changes, message, tmp_path):
    if changes == "nan":
        changes = dict(model={k: v.float() * math.nan for k, v in tiny_model_file()["model"].items()})
    torch.save(tiny_model_file(**changes), tmp_path / "model.pt")
    with pytest.raises(SystemExit) as err:
        S.eval_checkpoint(S.Args(eval_only=True, checkpoint=str(tmp_path / "model.pt")))
    assert str(err.value) == f"spr_plsm.py: error: --checkpoint {tmp_path / 'model.pt'}: {message}"
    torch.save(tiny_model_file(), tmp_path / "good.pt")  # and a good one: its shape and game replace the command line's
    args = S.Args(eval_only=True, checkpoint=str(tmp_path / "good.pt"), env="Pong", hidden_size=7, beta=1.0, seed=3)
    ckpt, model = S.eval_checkpoint(args)
    assert args.env == "Breakout" and args.hidden_size == 32 and model.qnet.head.num_actions == 4
    assert args.beta == 5.0 and args.seed == 3 and args.eval_only  # all but EVAL_FROM_CLI come from the file


def read_only_dir(tmp_path) -> Path:
    """A folder this process cannot write to: /sys for root (chmod does not stop root), else a chmod 500 folder."""
    if os.geteuid() == 0:
        return Path("/sys")
    (tmp_path / "ro").mkdir(mode=0o500)
    return tmp_path / "ro"


def test_run_dir_fails_in_one_line_and_leaves_nothing(tmp_path):
    (tmp_path / "file").write_text("")
    (tmp_path / "old" / "summary.json").mkdir(parents=True)
    (tmp_path / "old" / "model.pt").mkdir()
    (tmp_path / "old" / "videos").write_text("")
    ro = read_only_dir(tmp_path)
    cases = [
        (tmp_path / "file", {}, "is a file, not a directory"),
        (tmp_path / "file" / "run", {}, "cannot write to it (Not a directory)"),
        (ro, {}, "cannot write to it ("),  # (Permission denied), (Read-only file system)
        (ro / "new" / "run", {}, "cannot write to it ("),
        (tmp_path / "made" / ("x" * 300) / "run", {}, "cannot write to it (File name too long)"),  # "made" is removed
        (tmp_path / "old", {}, "summary.json there is a directory, so this run could not write it"),
        (tmp_path / "old", dict(save_model=True), "summary.json there is a directory"),
    ]
    for run_dir, flags, problem in cases:
        with pytest.raises(SystemExit) as err:
            S.make_run_dir(run_dir, S.Args(**flags))
        assert str(err.value).startswith(f"spr_plsm.py: error: --run-dir {run_dir}: {problem}"), str(err.value)
    (tmp_path / "old" / "summary.json").rmdir()
    blocked = {"save_model": "model.pt there is a directory", "capture_video": "videos there is not a directory, so --capture"}
    for flag, problem in blocked.items():
        with pytest.raises(SystemExit) as err:
            S.make_run_dir(tmp_path / "old", S.Args(**{flag: True}))
        assert str(err.value).startswith(f"spr_plsm.py: error: --run-dir {tmp_path / 'old'}: {problem}"), str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["file", "old", *(["ro"] if ro.parent == tmp_path else [])])
    assert not (ro / "new").exists()
    S.make_run_dir(tmp_path / "a" / "b", S.Args())  # a fresh nested one is made, empty
    assert (tmp_path / "a" / "b").is_dir() and not list((tmp_path / "a" / "b").iterdir())


def test_a_failed_or_interrupted_write_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    """summary.json, model.pt and checkpoint.pt go to a temporary file renamed over the old one: a full disk is one line
    naming the run dir and the file; a Ctrl-C inside torch.save's own write (which would otherwise end in torch's
    RuntimeError) is held until torch.save returns, then stops with the signal's exit status; neither leaves a
    temporary file."""
    path = tmp_path / "checkpoint.pt"
    path.write_text("the previous checkpoint")

    def full_disk(tmp):
        tmp.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    class FullDisk:  # torch.save into a file object whose write fails: torch passes the OSError on
        def __init__(self, *args):
            pass

        def write(self, data):
            raise OSError(28, "No space left on device")

    with monkeypatch.context() as mp:
        mp.setattr(S, "ProgressFile", FullDisk)
        for write in (lambda: S.atomic_write(path, full_disk), lambda: S.save_checkpoint(path, {"x": 1}, S.Progress(0))):
            with pytest.raises(SystemExit) as err:
                write()
            assert (
                str(err.value)
                == f"spr_plsm.py: error: --run-dir {tmp_path}: cannot write checkpoint.pt (No space left on device)"
            )
            assert path.read_text() == "the previous checkpoint" and [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]

    class CtrlC:  # the first progress check, after the first 16 MiB, gets a real SIGINT
        checks = 0

        def due(self):
            CtrlC.checks += 1
            if CtrlC.checks == 1:
                os.kill(os.getpid(), signal.SIGINT)
            return False

    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        S.stop_on_signals(tmp_path, False)
        with pytest.raises(SystemExit) as err:
            S.save_checkpoint(path, {"buffer": torch.zeros(10 * 2**20)}, CtrlC())
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert err.value.code == 130 and CtrlC.checks == 2  # held: torch.save wrote the second 16 MiB before the stop
    assert path.read_text() == "the previous checkpoint" and [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
    S.save_checkpoint(path, {"args": {}, "buffer": torch.zeros(5 * 2**20)}, S.Progress(0.0))  # and the write itself works
    saved = torch.load(path, weights_only=True)
    assert saved["script"] == "spr_plsm.py" and saved["buffer"].shape == (5 * 2**20,)


def test_track_without_wandb_is_one_line_before_the_run_dir(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit) as err:
        S.check_args(S.Args(track=True))  # __main__ calls check_args before it creates the run dir
    want = "--track needs wandb, which is not installed: pip install wandb (or pip install -e '.[track]')"
    assert str(err.value) == f"spr_plsm.py: error: {want}"


def test_check_memory_counts_the_model_and_buffer_and_draws_no_random_number(monkeypatch):
    before = (random.getstate(), np.random.get_state()[1].copy(), torch.get_rng_state())
    model_bytes, buffer_bytes = S.training_bytes(S.Args())
    S.check_args(S.Args())
    assert before[0] == random.getstate() and (before[1] == np.random.get_state()[1]).all()
    assert torch.equal(before[2], torch.get_rng_state())
    model = S.SPRModel(18, S.Args())
    weights, qnet = sum(p.numel() for p in model.parameters()), sum(t.numel() for t in model.qnet.state_dict().values())
    assert model_bytes == 4 * (4 * weights + 2 * qnet) and buffer_bytes == 100_000 * S.STEP_BYTES  # 107 and 675 MiB
    monkeypatch.setattr(os, "sysconf", lambda name: 2**18 if name == "SC_PHYS_PAGES" else 4096)  # a 1 GiB machine
    S.check_memory(S.Args(buffer_size=50_000))
    with pytest.raises(SystemExit) as err:
        S.check_memory(S.Args(buffer_size=200_000, total_timesteps=200_000))
    total, gib = model_bytes + 2 * buffer_bytes, 2**30
    parts = f"the replay buffer of 200000 steps {2 * buffer_bytes / gib:.1f}, the model with Adam and its targets "
    parts += f"{model_bytes / gib:.1f}"
    want = f"training needs about {total / gib:.1f} GiB ({parts}), more than this machine's 1.0 GiB; lower --buffer-size"
    assert str(err.value) == f"spr_plsm.py: error: {want} (or --hidden-size, --query-channels)"


@pytest.mark.slow
def test_bad_files_from_the_command_line_leave_nothing(run_script, checkpoint_files, tmp_path):
    """From the shell: another script's file for --eval-only, a corrupt checkpoint.pt for --resume, and weights that do
    not fit: one line, no traceback, and no run dir made."""
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"\x00" * 64)
    torch.save(tiny_model_file(num_actions=6), tmp_path / "six.pt")
    other, resume = checkpoint_files["tdmpc_plsm.py"][0], [*TINY, "--resume", "--run-dir", str(tmp_path / "run")]
    cases = [
        (["--eval-only", "--checkpoint", str(other)], f"--checkpoint {other}: made by tdmpc_plsm.py, not spr_plsm.py"),
        (resume, f"--resume {tmp_path / 'run' / 'checkpoint.pt'}: corrupt, or not a checkpoint (UnpicklingError)"),
        (["--eval-only", "--checkpoint", str(tmp_path / "six.pt")], f"--checkpoint {tmp_path / 'six.pt'}: has 6 actions"),
    ]
    for flags, message in cases:
        new = tmp_path / "new" / "run"
        proc = run_script("spr_plsm.py", *flags, *([] if "--run-dir" in flags else ["--run-dir", str(new)]), check=False)
        last = proc.stderr.strip().splitlines()[-1]
        assert proc.returncode == 1 and "Traceback" not in proc.stderr and last.startswith(f"spr_plsm.py: error: {message}")
        assert not (tmp_path / "new").exists() and sorted(p.name for p in (tmp_path / "run").iterdir()) == ["checkpoint.pt"]


@pytest.mark.slow
def test_the_issue_table_from_the_command_line(run_script):
    """Issue 16's rows, as a user types them: numpy's seed traceback, and a non-finite beta accepted until step 2000."""
    for flags in (["--seed", "4294967296"], ["--beta", "inf"]):
        proc = run_script("spr_plsm.py", *flags, check=False, timeout=60)
        last = proc.stderr.strip().splitlines()[-1]
        assert proc.returncode != 0 and "Traceback" not in proc.stderr and last.startswith(f"spr_plsm.py: error: {flags[0]}")


# ---------------------------------------------------------------- runs
# evaluations at step 150 and the end (180); the uninterrupted run checkpoints at 160, after the updates began at 140
RESUMABLE = [*TINY, "--eval-freq", "150", "--eval-freq-episodes", "1"]


@pytest.fixture(scope="module")
def whole_run(run_script, tmp_path_factory):
    """The uninterrupted tiny run that every interrupted and resumed one must match: (run dir, summary, scalars)."""
    whole = tmp_path_factory.mktemp("whole")
    run_script("spr_plsm.py", *RESUMABLE, "--checkpoint-freq", "160", "--run-dir", str(whole))
    return whole, check_summary(whole, plsm=True), read_scalars(whole)


def start_run(flags: list, run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, str(ROOT / "spr_plsm.py"), *flags, "--run-dir", str(run_dir)]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while not path.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    assert path.exists() and proc.poll() is None, f"{path} never appeared while the run ran"


def check_same_run(run_dir: Path, whole_run) -> None:
    """A resumed run ends with the uninterrupted run's evaluations and the same logged losses."""
    _, s, scalars = whole_run
    r = check_summary(run_dir, plsm=True)
    assert r["eval_returns"] == s["eval_returns"] and r["eval_curve"] == s["eval_curve"] and r["global_step"] == 180
    resumed = read_scalars(run_dir)
    for tag in ("losses/td", "losses/spr", "losses/plsm_reg"):  # the same training, not only the same eval numbers
        assert resumed[tag] == scalars[tag], tag


@pytest.mark.slow
def test_smoke_plsm_and_resume_after_sigkill_gives_the_same_numbers(run_script, whole_run, tmp_path):
    whole, s, scalars = whole_run
    assert s["global_step"] == 180 and [step for step, _ in s["eval_curve"]] == [150, 180]
    for tag in (
        "losses/total",
        "losses/td",
        "losses/spr",
        "losses/plsm_reg",
        "losses/spr_step1",
        "losses/spr_step5",
        "stats/z_norm",
        "stats/h_norm",
        "charts/SPS",
        "charts/episodic_return",
        "charts/episodic_length",
        "eval/episodic_return",
    ):
        assert tag in scalars and all(math.isfinite(v) for _, v in scalars[tag]), tag
    assert scalars["charts/episodic_length"][0] == (133, 133.0)
    assert (whole / "checkpoint.pt").is_file() and s["eval_truncated"] == 2 and s["human_normalized_score"] is None

    cut, flags = tmp_path / "cut", [*RESUMABLE, "--checkpoint-freq", "160"]
    proc = start_run(flags, cut)
    wait_for(cut / "checkpoint.pt", proc)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL and not (cut / "summary.json").exists()  # killed after step 160, mid-run
    run_script("spr_plsm.py", *flags, "--resume", "--run-dir", str(cut))
    check_same_run(cut, whole_run)
    changed = run_script("spr_plsm.py", *flags, "--beta", "1", "--resume", "--run-dir", str(cut), check=False)
    assert changed.returncode != 0 and "--beta 5.0 -> 1.0" in changed.stderr and "Traceback" not in changed.stderr


@pytest.mark.slow
def test_eval_only_evaluates_a_runs_checkpoint_pt_and_prints_the_line(run_script, whole_run, tmp_path):
    whole, *_ = whole_run
    flags = ["--eval-episodes", "2", "--eval-envs", "2", "--eval-max-steps", "60", "--run-dir", str(tmp_path / "e")]
    proc = run_script("spr_plsm.py", "--eval-only", "--checkpoint", str(whole / "checkpoint.pt"), *flags)
    e = check_summary(tmp_path / "e", plsm=True)
    assert e["global_step"] == 160 and e["eval_truncated"] == 2
    line = f"eval global_step=160: return {np.mean(e['eval_returns']):.1f} +- {np.std(e['eval_returns']):.1f} over 2"
    assert f"{line} episodes (2 of 2 episodes cut at --eval-max-steps 60), Breakout HNS -" in proc.stdout.splitlines()


@pytest.mark.slow
def test_ctrl_c_names_the_checkpoint_and_its_command_resumes_to_the_same_numbers(run_script, whole_run, tmp_path):
    """SIGINT after the first checkpoint (step 100, in the random prefill): exit 130 and one line naming checkpoint.pt
    and the command, which resumes the run to the uninterrupted run's numbers."""
    cut, flags = tmp_path / "cut", [*RESUMABLE, "--checkpoint-freq", "100"]
    proc = start_run(flags, cut)
    wait_for(cut / "checkpoint.pt", proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    prefix = f"spr_plsm.py: interrupted by SIGINT; resume from {cut / 'checkpoint.pt'} with: "
    assert last.startswith(prefix), last
    command = shlex.split(last[len(prefix) :])
    assert command == ["python", str(ROOT / "spr_plsm.py"), *flags, "--run-dir", str(cut), "--resume"]
    assert not list(cut.glob(".*.tmp")) and not (cut / "summary.json").exists()
    run_script("spr_plsm.py", *command[2:])
    check_same_run(cut, whole_run)


@pytest.mark.slow
def test_sigterm_in_a_checkpoint_write_keeps_the_last_one_and_leaves_no_temporary_file(tmp_path):
    """SIGTERM while checkpoint.pt is being rewritten (every 20 steps of the prefill): exit 143, the same line, the
    previous checkpoint.pt whole and no temporary file."""
    cut, flags = tmp_path / "cut", [*RESUMABLE, "--checkpoint-freq", "20"]
    proc = start_run(flags, cut)
    wait_for(cut / "checkpoint.pt", proc)
    wait_for(cut / ".checkpoint.pt.tmp", proc)  # the next write
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"spr_plsm.py: interrupted by SIGTERM; resume from {cut / 'checkpoint.pt'} with: python ")
    assert last.endswith(f" --run-dir {cut} --resume") and not list(cut.glob(".*.tmp"))
    ckpt = S.read_checkpoint(cut / "checkpoint.pt", "--resume", STATE_KEYS)
    assert ckpt["script"] == "spr_plsm.py" and ckpt["global_step"] % 20 == 0 and ckpt["global_step"] >= 20


@pytest.mark.slow
def test_interrupt_before_any_checkpoint_says_so(tmp_path):
    proc = start_run(TINY, tmp_path / "run")
    wait_for(tmp_path / "run", proc)  # the run dir exists once the signals are handled ...
    time.sleep(1.0)  # ... a moment after it is made
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    why = "no checkpoint.pt was written yet (see --checkpoint-freq), so it cannot be resumed"
    assert err.strip().splitlines()[-1] == f"spr_plsm.py: interrupted by SIGINT; {why}"


@pytest.mark.slow
def test_baseline_save_eval_only_and_determinism(run_script, tmp_path):
    flags = [*TINY, "--no-plsm", "--total-timesteps", "160", "--eval-max-steps", "120"]
    run_script("spr_plsm.py", *flags, "--save-model", "--run-dir", str(tmp_path / "a"))
    run_script("spr_plsm.py", *flags, "--run-dir", str(tmp_path / "b"))
    a, b = check_summary(tmp_path / "a", plsm=False), check_summary(tmp_path / "b", plsm=False)
    assert a["eval_returns"] == b["eval_returns"] and a["eval_curve"] == b["eval_curve"]  # same seed, same numbers
    assert read_scalars(tmp_path / "a")["losses/td"] == read_scalars(tmp_path / "b")["losses/td"]
    scalars = read_scalars(tmp_path / "a")
    assert "losses/plsm_reg" not in scalars and "stats/h_norm" not in scalars and "losses/spr" in scalars
    eval_flags = ["--eval-episodes", "2", "--eval-envs", "2", "--eval-max-steps", "120", "--capture-video"]
    proc = run_script(
        "spr_plsm.py",
        "--eval-only",
        "--checkpoint",
        str(tmp_path / "a" / "model.pt"),
        *eval_flags,
        "--run-dir",
        str(tmp_path / "e"),
    )
    e = check_summary(tmp_path / "e", plsm=False)
    assert e["eval_returns"] == a["eval_returns"] and e["global_step"] == 160  # the shape came from the checkpoint
    assert torch.load(tmp_path / "a" / "model.pt", weights_only=True)["script"] == "spr_plsm.py"
    line = f"eval global_step=160: return {a['eval_return_mean']:.1f} +- {a['eval_return_std']:.1f} over 2 episodes"
    assert f"{line} (2 of 2 episodes cut at --eval-max-steps 120), Breakout HNS -" in proc.stdout.splitlines()
    assert (tmp_path / "e" / "videos" / "eval.mp4").stat().st_size > 1000


# 20 random steps, then 2 updates per step from step 21 (the first with a sampleable index: 3 + n + K + 2 = 20 steps
# never are); an evaluation at step 25 ends the first period of --skip-nonfinite
NONFINITE = [*TINY, "--learning-starts", "20", "--total-timesteps", "30", "--eval-freq", "25", "--eval-freq-episodes", "1",
             "--eval-max-steps", "20"]  # fmt: skip


@pytest.mark.parametrize(
    "flags,message",
    [  # 1e39 is inf in float32: the SPR weight makes the loss term inf, the learning rate the parameters after one step
        (["--spr-weight", "1e39"], "non-finite loss term spr at update 1 (global_step=21); no checkpoint was written"),
        (["--learning-rate", "1e39", "--skip-nonfinite"], "(--skip-nonfinite cannot help) at update 1 (global_step=21); no"),
        (
            ["--spr-weight", "1e39", "--skip-nonfinite"],
            "loss in all 10 updates from global_step 0 (--skip-nonfinite skipped them) "
            "at update 10 (global_step=25); no checkpoint was written",
        ),
        # one good update (parameters near 1e30, finite), then an overflowing loss on every batch: the first period
        # (steps 21-25) had a good update and is evaluated, the second (26-30) had none
        (["--learning-rate", "1e30", "--skip-nonfinite"], "loss in all 10 updates from global_step 25 (--skip-nonfinite"),
    ],
)
@pytest.mark.slow
def test_nonfinite_values_stop_with_one_line(flags, message, run_script, tmp_path):
    proc = run_script("spr_plsm.py", *NONFINITE, *flags, "--run-dir", str(tmp_path / "run"), check=False)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and lines[-1].startswith("spr_plsm.py: error: ")
    assert message in lines[-1] and not (tmp_path / "run" / "summary.json").exists(), lines[-1]
    if "1e30" in flags:
        assert "eval global_step=25: return " in proc.stdout  # the first period went on
        assert read_scalars(tmp_path / "run")["charts/skipped_updates"][-1] == (30, 19.0)


@pytest.mark.slow
def test_progress_lines_in_every_long_phase(run_script, tmp_path):
    """--progress-interval 0 prints every progress line: each agent step of the random prefill (with its own ETA) and
    of training, each step of an evaluation, and each 16 MiB of checkpoint.pt (90 MiB at this config); every one ends
    with the run's ETA ('?' until the updates have begun, then from the rate since they did; the final evaluation's is
    its own), and no line shows nan ('-' until a game has ended). The evaluations are marked cut short."""
    time_left = r"(\d+:\d\d:\d\d|\?)"
    flags = [*NONFINITE, "--checkpoint-freq", "25", "--progress-interval", "0"]
    out = run_script("spr_plsm.py", *flags, "--run-dir", str(tmp_path / "run")).stdout.splitlines()
    assert not [line for line in out if "nan" in line]
    steps = [line for line in out if line.startswith("global_step=")]
    speeds = [float(re.match(r"global_step=\d+ SPS=(\d\d+|\d\.\d) episodic_return=", line)[1]) for line in steps]
    assert min(speeds) > 0  # SPS < 10 has a decimal: the long runs' 0.5 steps/s is not 0
    assert [int(line.split()[0].removeprefix("global_step=")) for line in steps] == list(range(1, 31))
    prefill = rf" episodic_return=-, ETA {time_left} for the random prefill, run ETA \?$"
    assert all(re.search(prefill, line) for line in steps[:20]), steps[:20]
    training = r" episodic_return=- total=\S+ td=\S+ spr=\S+ plsm_reg=\S+ z_norm=\S+ h_norm=\S+, run ETA \d+:\d\d:\d\d$"
    assert all(re.search(training, line) for line in steps[20:]) and steps[-1].endswith(", run ETA 0:00:00")
    evals = [line for line in out if line.startswith("  eval episodes ")]
    assert [line.split(",")[0:2] for line in evals] == [["  eval episodes 1-1/1", f" step {t}/20"] for t in range(20)] + [
        ["  eval episodes 1-2/2", f" step {t}/20"] for t in range(20)
    ]  # the evaluation at step 25 (1 episode), then the final one (2 side by side), each cut at 20 steps
    assert all(re.search(rf", 1 playing, eval ETA at most {time_left}, run ETA \d+:\d\d:\d\d$", line) for line in evals[:20])
    assert all(re.search(r", 2 playing, eval ETA at most (\S+), run ETA at most \1$", line) for line in evals[20:])
    assert "eval global_step=25: return 0.0 +- 0.0 over 1 episodes (1 of 1 episodes cut at --eval-max-steps 20)" in out
    final = r"eval global_step=30: return \S+ \+- \S+ over 2 episodes \(2 of 2 episodes cut at --eval-max-steps 20\), "
    assert any(re.fullmatch(final + "Breakout HNS -", line) for line in out)
    writes = [line for line in out if line.startswith("  writing checkpoint.pt: ")]
    size = (tmp_path / "run" / "checkpoint.pt").stat().st_size
    assert len(writes) == size // 2**24 >= 5
    write = r"  writing checkpoint.pt: \d+ of about \d\d MiB, ETA \d+:\d\d:\d\d, run ETA \d+:\d\d:\d\d"
    assert all(re.fullmatch(write, line) for line in writes)


def test_learning_check_draws_the_papers_boxing_scores(tmp_path):
    """benchmarks/learning_check.py on two SPR runs, one finished (summary.json) and one still going (checkpoint.pt
    only, --env as ALE names it): their eval curves in agent steps, the paper's per-game means at 100k beside them;
    another script's run is refused in one line."""
    finished, running = tmp_path / "plsm", tmp_path / "spr"
    finished.mkdir()
    running.mkdir()
    summary = {"script": "spr_plsm.py", "args": {"env": "Boxing", "plsm": True}, "eval_curve": [[10000, -3.5], [100000, 21.2]]}
    (finished / "summary.json").write_text(json.dumps(summary))
    state = {"script": "spr_plsm.py", "args": {"env": "ALE/Boxing-v5", "plsm": False}, "eval_curve": [[10000, 1.25]]}
    torch.save({**state, "buffer": {"obs": torch.zeros(4, 84, 84, dtype=torch.uint8)}}, running / "checkpoint.pt")
    out = tmp_path / "boxing.png"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "learning_check.py"), str(finished), str(running), "--out", str(out)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert proc.stdout.splitlines() == [
        "| agent steps | SPR + PLSM (ours) | SPR (ours) | paper at 100k: SPR / SPR + PLSM |",
        "|---|---|---|---|",
        "| 10000 | -3.5 | 1.2 |  |",
        "| 100000 | 21.2 |  | 35.7 / 28.4 |",
        f"wrote {out}",
    ]
    assert out.read_bytes().startswith(b"\x89PNG")
    (running / "summary.json").write_text(json.dumps({**summary, "script": "repo_plsm.py"}))  # another script's run
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "learning_check.py"), str(running)], capture_output=True, text=True
    )
    assert proc.returncode == 1 and proc.stderr.strip() == (
        f"error: {running} is a repo_plsm.py run; this check plots tdmpc_plsm.py, tdmpc2_plsm.py, spr_plsm.py runs"
    )
