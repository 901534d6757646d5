"""SPR against its reference fixture, tests/data/spr_update.pt (README section 2): one `optimize_agent` update of
mila-iqia/spr + rlpyt, float32, tiny head (hidden 2), augmentation off. spr_plsm.py --no-plsm, loaded with the
reference parameters and noise and fed the stored batch, runs its own `update()` once; every stored output is then
compared at the README's tolerance, 1e-5 relative per tensor.

The run goes through `update()` itself, with four things swapped from outside the script: the augmentation becomes
the reference's `--augmentation none` (obs / 255 only); `head.reset_noise()` loads the stored online epsilons instead
of drawing; `clip_grad_norm_` records the pre-clip gradients and norms before clipping; a profile hook reads the
locals of `compute_losses` when it returns (the per-sample terms, as the fixture's generator read the reference's).
"""

import contextlib
import copy
import sys

import numpy as np
import pytest
import torch
from test_golden import compare, load, rel_diff

import spr_plsm as S

TOL = 1e-5  # README "Tolerances": float32, 1e-5 relative per tensor

# Reference module (src/models.py SPRCatDqnModel) -> this repo's SPRModel. The leaf names below a module (weight, bias,
# weight_mu, weight_sigma, weight_epsilon, bias_*, running_mean, running_var, num_batches_tracked) are the same.
MODULES = {
    "conv.conv.0": "qnet.encoder.0",  # Conv2d(4, 32, 8, s4), ReLU
    "conv.conv.2": "qnet.encoder.2",  # Conv2d(32, 64, 4, s2), ReLU
    "conv.conv.4": "qnet.encoder.4",  # Conv2d(64, 64, 3, s1), ReLU, renormalize
    "head.value.1": "qnet.head.value_hidden",  # NoisyLinear 3136 -> hidden
    "head.value.3": "qnet.head.value_out",  # NoisyLinear hidden -> 51
    "head.advantage_hidden.1": "qnet.head.adv_hidden",  # NoisyLinear 3136 -> hidden
    "head.advantage_out": "qnet.head.adv_out",  # NoisyLinear hidden -> 4 * 51, action-major
    "dynamics_model.network.0.net.0": "transition.network.0",  # Conv2dSame(68, 64, 3): zero padding 1
    "dynamics_model.network.2": "transition.network.2",  # BatchNorm2d(64), train mode, after the ReLU
    "dynamics_model.network.3.net.0": "transition.network.3",  # Conv2dSame(64, 64, 3)
    "global_final_classifier.0": "predictor",  # Linear(2 hidden, 2 hidden)
}
# `head.advantage_bias` (51,) is zero and is added to every action's advantage, so the dueling mean cancels it: this
# repo has no counterpart. The reference's reward predictor (loss weight 0, gradient exactly 0) and action embedding
# (unused, no gradient) are not in the fixture's parameters, and this repo has neither.
NO_COUNTERPART = ("head.advantage_bias",)


def repo_name(ref_name: str) -> str:
    module, _, leaf = ref_name.rpartition(".")
    return f"{MODULES[module]}.{leaf}"


def fixture_args(cfg: dict) -> S.Args:
    """The script's Args for the fixture's config; the rest of the reference config is the script's fixed design."""
    assert cfg["dueling"] and cfg["double_dqn"] and cfg["renormalize"] and cfg["classifier"] == "q_l1"
    assert cfg["q_l1_type"] == ["value", "advantage"] and cfg["final_classifier"] == "linear" and cfg["norm_type"] == "bn"
    assert cfg["dynamics_blocks"] == 0 and cfg["residual_tm"] == 0 and cfg["augmentation"] == ["none"]
    assert cfg["t0_spr_loss_weight"] == cfg["reward_loss_weight"] == cfg["model_rl_weight"] == 0  # terms the repo drops
    return S.Args(env="Breakout", plsm=False, batch_size=cfg["batch_size"], hidden_size=cfg["dqn_hidden_size"],
                  jumps=cfg["jumps"], n_step=cfg["n_step"], gamma=cfg["discount"], n_atoms=cfg["n_atoms"],
                  v_min=cfg["v_min"], v_max=cfg["v_max"], noisy_std=cfg["noisy_nets_std"],
                  spr_weight=cfg["model_spr_weight"], momentum_tau=cfg["momentum_tau"],
                  clip_grad_norm=cfg["clip_grad_norm"], learning_rate=cfg["optimizer"]["lr"],
                  adam_eps=cfg["optimizer"]["eps"], pri_alpha=cfg["pri_alpha"], pri_beta0=cfg["pri_beta"])  # fmt: skip


@contextlib.contextmanager
def locals_at_return(code):
    """Collect the locals of every frame running `code` as it returns (sys.setprofile, so nothing inside changes)."""
    seen = {}

    def hook(frame, event, arg):
        if event == "return" and frame.f_code is code:
            seen.update(frame.f_locals)

    previous = sys.getprofile()
    sys.setprofile(hook)
    try:
        yield seen
    finally:
        sys.setprofile(previous)


def run_fixture_update(fx: dict, mutate=None) -> dict:
    """Build spr_plsm's model and targets from the fixture and run the script's `update()` once on the stored batch.
    `mutate(mp, model, learner)` may break one thing first (the mutation check); it gets the MonkeyPatch."""
    args = fixture_args(fx["config"])
    torch.manual_seed(0)  # the init is overwritten below; seeded only so that nothing depends on the global RNG
    model = S.SPRModel(fx["config"]["num_actions"], args)
    ref_state = {**fx["reference_params"], **fx["reference_buffers"]}
    # strict: the mapping covers every parameter and buffer of the repo's model, online noise and BN stats included
    model.load_state_dict({repo_name(k): v for k, v in ref_state.items() if k not in NO_COUNTERPART})
    # as the script's main builds them; at the reference's first update both targets equal the online net, and only
    # the Q target's NoisyNet epsilons differ
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    for p in (*target_q.parameters(), *spr_target.parameters()):
        p.requires_grad_(False)
    for k, v in fx["target_noise"].items():
        target_q.get_buffer(repo_name(k).removeprefix("qnet.")).copy_(v)
    q_pairs, spr_pairs = S.target_pairs(model, target_q, spr_target)
    learner = {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)
    support, cpu = torch.linspace(args.v_min, args.v_max, args.n_atoms), torch.device("cpu")
    b = fx["batch"]
    np_batch = {"idx": b["T_idxs"].numpy(), "obs": b["obs"].numpy(), "next_obs": b["next_obs"].numpy(),
                "actions": b["actions"].numpy(), "dones": b["dones"].numpy().astype(np.float32),
                "returns": b["returns"].numpy(), "done_n": b["done_n"].numpy().astype(np.float32),
                "weights": b["is_weights"].numpy()}  # fmt: skip
    names = {p: n for n, p in model.named_parameters()}
    out = {"model_before": copy.deepcopy(model), "model": model, "learner": learner, "noise_draws": 0, "clip_calls": [],
           "spr_loss": []}  # fmt: skip
    real_clip, real_spr_loss = torch.nn.utils.clip_grad_norm_, S.spr_loss

    def online_noise():  # the epsilons the reference's head.reset_noise() drew under noise_seed
        out["noise_draws"] += 1
        for k, v in fx["reference_buffers"].items():
            if k.endswith("_epsilon"):
                model.get_buffer(repo_name(k)).copy_(v)

    def recording_clip(parameters, max_norm, *a, **kw):
        parameters = list(parameters)
        if not out["clip_calls"]:  # the first clip: every gradient is still the raw d total / d theta
            out["grads"] = {names[p]: p.grad.clone() for p in model.parameters() if p.grad is not None}
        norm = real_clip(parameters, max_norm, *a, **kw)
        out["clip_calls"].append(([names[p] for p in parameters], norm, torch.linalg.vector_norm(
            torch.stack([torch.linalg.vector_norm(p.grad) for p in parameters]))))  # fmt: skip
        return norm

    def recording_spr_loss(pred, target):
        loss = real_spr_loss(pred, target)
        out["spr_loss"].append(loss.detach().clone())
        return loss

    with pytest.MonkeyPatch.context() as mp:
        if mutate is not None:
            mutate(mp, model, learner)
        mp.setattr(S, "augment", lambda x: x.float() / 255.0)  # --augmentation none: the transform is the identity
        mp.setattr(model.qnet.head, "reset_noise", online_noise)
        mp.setattr(torch.nn.utils, "clip_grad_norm_", recording_clip)
        mp.setattr(S, "spr_loss", recording_spr_loss)
        with locals_at_return(S.compute_losses.__code__) as seen:
            out["priorities"], out["values"] = S.update(model, learner, optimizer, np_batch, args, support, cpu)
    out["locals"], out["args"] = seen, args
    return out


@pytest.fixture(scope="module")
def fx():
    return load("spr_update.pt")


@pytest.fixture(scope="module")
def run(fx):
    return run_fixture_update(fx)


def c51_pairs(run: dict, ref: dict) -> dict:
    L = run["locals"]
    return {"c51_loss_per_sample": (L["ce"], ref["c51_loss_per_sample"]),
            "kl_priorities": (L["kl"], ref["kl_priorities"]),
            "priorities_to_buffer": (torch.from_numpy(run["priorities"]), ref["priorities_to_buffer"]),
            "c51_loss_weighted_mean": (torch.tensor(run["values"]["td"]), ref["c51_loss_weighted_mean"])}  # fmt: skip


def spr_pairs(run: dict, ref: dict) -> dict:
    """The SPR outputs for k = 1..K. Row 0 of the reference's per-step tensors is the t0 term, which has weight 0 in
    the reference config and which this repo does not compute; test_spr_fixture_t0_term checks it separately."""
    L, K, w = run["locals"], run["args"].jumps, run["args"].spr_weight
    masked = ref["spr_loss_per_step_unmasked"][1:] * ref["nonterminals"][1:]  # (K, B)
    pairs = {"spr_loss_per_step_unmasked[1:]": (run["spr_loss"][0].T, ref["spr_loss_per_step_unmasked"][1:]),
             "nonterminals[1:]": (L["nonterminal"].T, ref["nonterminals"][1:]),
             "spr_loss_per_sample": (L["spr_k"].mean(1), ref["spr_loss_per_sample"]),
             "model_spr_loss_weighted_mean": (torch.tensor(run["values"]["spr"] / w), ref["model_spr_loss_weighted_mean"]),
             "total_loss": (torch.tensor(run["values"]["total"]), ref["total_loss"])}  # fmt: skip
    for k in range(1, K + 1):  # the logged per-step values: the batch mean of the masked row k, no IS weights
        pairs[f"spr_step{k} (logged)"] = (torch.tensor(run["values"][f"spr_step{k}"]), masked[k - 1].mean())
    return pairs


def grad_pairs(run: dict, ref: dict) -> dict:
    return {k: (run["grads"][repo_name(k)], g) for k, g in ref["grads"].items() if k not in NO_COUNTERPART}


def norm_pairs(run: dict, ref: dict) -> dict:
    (_, stem, _), (_, dynamics, _) = run["clip_calls"]
    return {"grad_norm_stem": (stem, ref["grad_norm_stem"]), "grad_norm_dynamics": (dynamics, ref["grad_norm_dynamics"])}


def test_spr_fixture_c51_loss_and_priorities(fx, run):
    compare(c51_pairs(run, fx["outputs"]), TOL, "SPR C51 and priorities")
    assert run["noise_draws"] == 1  # update() drew the online noise once, through head.reset_noise(), before the loss
    # The pinned rlpyt's done_n is d_t alone, the textbook one any(d_t..d_{t+n-1}). This batch has no done in
    # d_{t+1}..d_{t+n-1}, so both rules give the stored done_n: the fixture cannot tell them apart (README section 2).
    b, n = fx["batch"], run["args"].n_step
    raw = b["raw_dones_t_to_t_plus_n"]
    assert torch.equal(raw[:, 0], b["done_n"]) and torch.equal(raw[:, :n].any(1), b["done_n"])


def test_spr_fixture_spr_loss_and_total(fx, run):
    compare(spr_pairs(run, fx["outputs"]), TOL, "SPR loss terms and total")
    assert len(run["spr_loss"]) == 1  # one spr_loss call over all K steps


def test_spr_fixture_t0_term(fx, run):
    """The reference computes an SPR term at t0 (the predictor on z_0's projection against the target's projection of
    obs_t), masked by d_t and weighted 0. This repo drops it; the script's own blocks, at the update's z_0 and target
    encoder, still give the reference's row 0 and its weighted mean."""
    L, ref, w = run["locals"], fx["outputs"], fx["batch"]["is_weights"]
    # the online blocks before the Adam step; the SPR target was copied from them before the step
    spr_target, qnet, predictor = run["learner"]["spr_target"], run["model_before"].qnet, run["model_before"].predictor
    with torch.no_grad():
        row0 = S.spr_loss(predictor(qnet.head.project(L["z0"])), spr_target.head.project(spr_target.latent(L["x0"])))
    nonterminal0 = 1 - fx["batch"]["dones"][:, 0].float()  # 1 - sign(cumsum(d_t..d_t))
    compare({"spr_loss_per_step_unmasked[0]": (row0, ref["spr_loss_per_step_unmasked"][0]),
             "nonterminals[0]": (nonterminal0, ref["nonterminals"][0]),
             "t0_spr_loss_weighted_mean": ((row0 * nonterminal0 * w).mean(), ref["t0_spr_loss_weighted_mean"])},
            TOL, "SPR t0 term (weight 0)")  # fmt: skip


def test_spr_fixture_gradients(fx, run):
    ref = fx["outputs"]
    compare(grad_pairs(run, ref), TOL, "SPR gradients before clipping")
    model = run["model"]
    mapped = {repo_name(k) for k in fx["reference_params"] if k not in NO_COUNTERPART}
    assert {n for n, _ in model.named_parameters()} == mapped and set(run["grads"]) == mapped  # every one got a gradient
    # head.advantage_bias: the dueling mean cancels it, so its reference gradient is rounding noise (~1e-9, against
    # gradients of order 1), and leaving it out changes nothing else
    assert ref["grads"]["head.advantage_bias"].abs().max() < 1e-8 * ref["grad_norm_stem"]
    # the reference's zero-gradient reward predictor and gradient-less action embedding: no counterpart in this repo
    assert all(v == 0 for v in ref["zero_grad_params"].values()) and ref["params_without_grad"]
    assert not any(k.startswith(m) for k in (*ref["zero_grad_params"], *ref["params_without_grad"]) for m in MODULES)


def test_spr_fixture_grad_norms_and_clipping(fx, run):
    """Two groups clipped separately at 10, as the reference: the stem (encoder + head; the reference's also holds
    advantage_bias, whose gradient is ~1e-9) and the transition (the reference's also holds the zero reward predictor).
    The predictor is not clipped."""
    compare(norm_pairs(run, fx["outputs"]), TOL, "SPR pre-clip grad norms")
    model, max_norm = run["model"], run["args"].clip_grad_norm
    (stem_names, _, stem_after), (dyn_names, _, dyn_after) = run["clip_calls"]
    assert stem_names == [f"qnet.{n}" for n, _ in model.qnet.named_parameters()]
    assert dyn_names == [f"transition.{n}" for n, _ in model.transition.named_parameters()]
    assert fx["outputs"]["grad_norm_stem"] > max_norm and fx["outputs"]["grad_norm_dynamics"] > max_norm
    assert rel_diff(stem_after, torch.tensor(max_norm)) < TOL and rel_diff(dyn_after, torch.tensor(max_norm)) < TOL
    compare({f"predictor.{n} (after the step)": (p.grad, fx["outputs"]["grads"][f"global_final_classifier.0.{n}"])
             for n, p in model.predictor.named_parameters()}, TOL, "SPR predictor gradients, unclipped")  # fmt: skip
