"""Reference-fixture tests: this repo's modules, loaded with the reference implementations' own parameters and fed
their stored batches and noise draws, must reproduce the numbers the reference code computed.

The fixtures in tests/data/ were computed by the reference code itself (nicklashansen/tdmpc, nicklashansen/tdmpc2,
mila-iqia/spr with rlpyt at SPR's pin, zchuning/repo, tkipf/c-swm), patched only to run on a CPU; tests/data/README.md
gives their provenance, keys and tolerances. Each test maps the reference parameter names onto this repo's layers (the
mapping is written once, in the test), runs this repo's own loss and update code, and compares every stored output.
"""

import ast
import contextlib
import copy
import inspect
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import ROOT

import cwm_plsm as C
import repo_plsm
import spr_plsm as S
import tdmpc2_plsm as T2
import tdmpc_plsm as T

DATA = ROOT / "tests" / "data"


def load(name: str) -> dict:
    return torch.load(DATA / name, weights_only=False)


def rel_diff(got: torch.Tensor, ref: torch.Tensor) -> float:
    """The README's relative difference: max|a - b| / max|ref|, per tensor (absolute where ref is all zero)."""
    got, ref = torch.as_tensor(got).detach().double(), torch.as_tensor(ref).detach().double()
    assert got.shape == ref.shape, f"shape {tuple(got.shape)} != reference {tuple(ref.shape)}"
    scale = ref.abs().max().item() if ref.numel() else 0.0
    diff = (got - ref).abs().max().item() if ref.numel() else 0.0
    return diff / scale if scale > 0 else diff


def compare(pairs: dict, tol: float, label: str) -> dict:
    """Compare every {name: (got, reference)} pair; fail once, listing every tensor over tol with its difference."""
    diffs = {name: rel_diff(got, ref) for name, (got, ref) in pairs.items()}
    worst = max(diffs, key=diffs.get)
    print(f"{label}: {len(diffs)} tensors, largest relative difference {diffs[worst]:.2e} ({worst})")
    bad = {name: f"{d:.3e}" for name, d in diffs.items() if not d <= tol}  # `not <=` also catches NaN
    assert not bad, f"{label}: {len(bad)} of {len(diffs)} tensors differ from the reference by more than {tol:g}: {bad}"
    return diffs


@contextlib.contextmanager
def locals_of(codes: dict):
    """{name: code object} -> {name: the locals of the frames running that code, read as each returns}; a later call's
    values replace an earlier one's. sys.setprofile reads them from outside, so nothing inside changes."""
    seen = {name: {} for name in codes}
    names = {code: name for name, code in codes.items()}

    def hook(frame, event, arg):
        if event == "return" and frame.f_code in names:
            seen[names[frame.f_code]].update(frame.f_locals)

    previous = sys.getprofile()
    sys.setprofile(hook)
    try:
        yield seen
    finally:
        sys.setprofile(previous)


@contextlib.contextmanager
def locals_at_return(code):
    """Collect the locals of every frame running `code` as it returns (sys.setprofile, so nothing inside changes)."""
    with locals_of({"f": code}) as seen:
        yield seen["f"]


# ---------------------------------------------------------------------------------------------------------------------
# TD-MPC v1 (nicklashansen/tdmpc @ f4d85ec), one TDMPC.update, float64: the baseline and PLSM built on the reference
# ---------------------------------------------------------------------------------------------------------------------
TDMPC_FIXTURES = {False: "tdmpc_v1_update.pt", True: "tdmpc_v1_plsm_update.pt"}
TDMPC_TOL = 1e-12  # tests/data/README.md: float64, another layout reaches the same values up to rounding


def told_layout(model: nn.Module) -> dict:
    """reference name -> (this repo's parameter name, a view of that parameter in the reference's layout).

    tdmpc_plsm.TOLD holds tdmpc's own networks under tdmpc's names (`_encoder`, `_dynamics`, `_reward`, `_pi`, `_Q1`,
    `_Q2`, and PLSM's `_query` as in the fixture built on the reference), so the mapping is one to one."""
    return {name: (name, lambda t: t) for name, _ in model.named_parameters()}


def in_reference_layout(tensors: dict, layout: dict) -> dict:
    """this repo's {name: tensor} (parameters or their gradients), read out under the reference's names"""
    return {ref: view(tensors[ours]) for ref, (ours, view) in layout.items() if tensors[ours] is not None}


def load_told(model: nn.Module, state: dict, layout: dict) -> None:
    params = dict(model.named_parameters())
    assert sorted(layout) == sorted(state), "the mapping must cover every reference parameter"
    assert sum(p.numel() for p in params.values()) == sum(t.numel() for t in state.values()), "and every one of ours"
    with torch.no_grad():
        for ref, (ours, view) in layout.items():
            view(params[ours]).copy_(state[ref])


class FixtureBuffer:
    """The stored batch in tdmpc_plsm.ReplayBuffer.sample's tuple, and the priorities update() hands back."""

    def __init__(self, batch: dict):
        self.batch = (batch["obs"], batch["next_obses"], batch["action"], batch["reward"], batch["idxs"], batch["weights"])
        self.priorities = None

    def sample(self, batch_size: int):
        assert batch_size == len(self.batch[0])
        return self.batch

    def update_priorities(self, idxs, priorities):
        assert torch.equal(idxs, self.batch[4])
        self.priorities = priorities


class RecordingAdam:
    """The model's Adam, recording the gradients it steps on and the parameters after its step."""

    def __init__(self, optim, model):
        self.optim, self.model = optim, model

    def zero_grad(self, set_to_none=True):
        self.optim.zero_grad(set_to_none=set_to_none)

    def step(self):
        self.grads = {n: None if p.grad is None else p.grad.clone() for n, p in self.model.named_parameters()}
        self.optim.step()
        self.params = {n: p.detach().clone() for n, p in self.model.named_parameters()}


def feed_randn_like(monkeypatch, draws: list) -> list:
    """torch.randn_like returns the reference's stored standard-normal draws, in order (the policy noise)."""
    queue = list(draws)

    def randn_like(x, **kwargs):
        eps = queue.pop(0)
        assert eps.shape == x.shape, f"draw of shape {tuple(eps.shape)} where the code asks for {tuple(x.shape)}"
        return eps.to(x.dtype)

    monkeypatch.setattr(torch, "randn_like", randn_like)
    return queue


def run_tdmpc_fixture(plsm: bool, monkeypatch, loss_fn=T.model_loss) -> tuple[dict, dict]:
    """One tdmpc_plsm.update() at the reference parameters on the stored batch and noise: (ours, reference) pairs."""
    fx = load(TDMPC_FIXTURES[plsm])
    cfg, out = fx["config"], fx["outputs"]
    assert cfg["plsm"] == plsm and cfg["dtype"] == "float64"
    args = T.resolve_defaults(
        T.Args(
            plsm=plsm,
            beta=cfg["beta"] if plsm else None,
            latent_dim=cfg["latent_dim"],
            mlp_dim=cfg["mlp_dim"],
            enc_dim=cfg["enc_dim"],
            horizon=cfg["horizon"],
            batch_size=cfg["batch_size"],
            learning_rate=cfg["lr"],
            rho=cfg["rho"],
            consistency_coef=cfg["consistency_coef"],
            reward_coef=cfg["reward_coef"],
            value_coef=cfg["value_coef"],
            discount=cfg["discount"],
            min_std=cfg["min_std"],
            grad_clip_norm=cfg["grad_clip_norm"],
            tau=cfg["tau"],
            update_freq=cfg["update_freq"],
        )
    )
    model = T.TOLD(cfg["obs_shape"][0], cfg["action_dim"], args).double()
    layout = told_layout(model)
    load_told(model, fx["reference_params"], layout)
    target = copy.deepcopy(model).requires_grad_(False)
    load_told(target, fx["target_params"], layout)
    reference_model = copy.deepcopy(model)  # for the value estimate, at the reference parameters

    optim, pi_optim = T.make_optimizers(model, args)
    assert optim.defaults["betas"] == tuple(cfg["adam"]["betas"]) and optim.defaults["eps"] == cfg["adam"]["eps"]
    recording = RecordingAdam(optim, model)
    buffer = FixtureBuffer(fx["batch"])
    per_sample = {}

    def recording_loss(*a):
        result = loss_fn(*a)
        per_sample.update(result[4], zs=result[3])
        return result

    noise = fx["noise"]
    queue = feed_randn_like(monkeypatch, [noise["td_target_pi_eps"].flatten(0, 1), noise["pi_loss_eps"].flatten(0, 1)])
    stats = T.update(model, target, recording, pi_optim, buffer, args, n_updates=cfg["update_step"], loss_fn=recording_loss)
    assert not queue, "update() must draw exactly the reference's policy noise"
    ve = fx["value_estimate"]
    feed_randn_like(monkeypatch, [ve["pi_eps"]])
    value = T.estimate_value(reference_model, ve["z"], ve["actions"], args)

    grads = in_reference_layout(recording.grads, layout)
    pi_grads = {n: p.grad for n, p in model._pi.named_parameters()}
    pairs = {
        "consistency_loss": (per_sample["consistency_loss"], out["consistency_loss"]),
        "reward_loss": (per_sample["reward_loss"], out["reward_loss"]),
        "value_loss": (per_sample["value_loss"], out["value_loss"]),
        "total_loss": (per_sample["total"], out["total_loss"]),
        "td_target": (per_sample["td_target"], out["td_target"]),
        "weighted_loss": (stats["total_loss"], out["weighted_loss"]),
        "priorities": (buffer.priorities, out["priorities"][:, 0]),
        "grad_norm": (stats["grad_norm"], out["grad_norm"]),
        "pi_loss": (stats["pi_loss"], out["pi_loss"]),
        "pi_grad_norm": (torch.linalg.vector_norm(torch.cat([g.flatten() for g in pi_grads.values()])), out["pi_grad_norm"]),
        "value_estimate": (value, ve["value"][:, 0]),
        **{f"grad {n}": (grads[n], g) for n, g in out["grads"].items()},
        **{f"pi_grad _pi.{n}": (g, out["pi_grads"][f"_pi.{n}"]) for n, g in pi_grads.items()},
    }
    after = {
        "after model step": (recording.params, fx["params_after_model_step"]),
        "after update": (dict(model.named_parameters()), fx["params_after_update"]),
        "target after EMA": (dict(target.named_parameters()), fx["target_after_update"]),
    }
    for label, (ours, ref) in after.items():
        pairs.update({f"{label} {n}": (t, ref[n]) for n, t in in_reference_layout(ours, layout).items()})
    if plsm:  # PLSM: sum_t rho^t sum over h's elements, unweighted by beta
        pairs["plsm_loss"] = (per_sample["plsm_reg"], out["plsm_loss"])
    pairs["zs"] = (per_sample["zs"], out["zs"])  # the detached latents update() hands to the policy loss
    without_grad = sorted(n for n, g in grads.items() if g is None) + sorted(
        ref for ref, (ours, _) in layout.items() if recording.grads[ours] is None
    )
    assert without_grad == sorted(out["params_without_grad"]), "the model loss must reach every parameter but pi's"
    return pairs, out


@pytest.mark.parametrize("plsm", [False, True], ids=["tdmpc", "tdmpc-plsm"])
def test_tdmpc_update_matches_reference(plsm, monkeypatch):
    """Every loss term per sample, the TD targets, the weighted loss, the priorities, all gradients before clipping,
    the policy loss and its gradients, the value estimate, the parameters after Adam and the target after the EMA."""
    pairs, out = run_tdmpc_fixture(plsm, monkeypatch)
    diffs = compare(pairs, TDMPC_TOL, TDMPC_FIXTURES[plsm])
    assert len([k for k in diffs if k.startswith("grad ")]) == len(out["grads"]) >= 32


# ---------------------------------------------------------------------------------------------------------------------
# TD-MPC2 (nicklashansen/tdmpc2 @ e9f5932), one TDMPC2.plan and one TDMPC2.update (model, policy, target Qs), float64:
# the baseline and PLSM built on the reference in tdmpc2_plsm.py's form (tests/data/README.md, section 7)
#
# tdmpc2_plsm.py's own WorldModel, RunningScale and optimisers, loaded with the reference parameters and made float64
# with `.double()` (the script computes in its model's dtype), run the script's own plan() and update() once each on
# the stored inputs. Every random draw is the reference's: torch.randn / randn_like / randperm and Tensor.exponential_
# hand out the stored draws in the recorded order, each checked for its kind and shape, and F.dropout applies the
# stored masks. From outside, a profile hook reads the locals of plan, model_loss, policy_loss and RunningScale.update
# as they return, and a wrapper around clip_grad_norm_ keeps the gradients before clipping (π's clip is active).
# ---------------------------------------------------------------------------------------------------------------------
TDMPC2_FIXTURES = {False: "tdmpc2_update.pt", True: "tdmpc2_plsm_update.pt"}
TDMPC2_TOL = 1e-10  # README section 7: float64; the rounding of another layout sits about 4 orders below
# config keys that are tdmpc2_plsm.Args fields of the same name and meaning (`lr` is --learning-rate)
TDMPC2_ARGS = (
    "latent_dim",
    "mlp_dim",
    "enc_dim",
    "num_enc_layers",
    "num_q",
    "simnorm_dim",
    "dropout",
    "batch_size",
    "enc_lr_scale",
    "grad_clip_norm",
    "consistency_coef",
    "reward_coef",
    "value_coef",
    "rho",
    "tau",
    "discount",
    "horizon",
    "iterations",
    "num_samples",
    "num_elites",
    "num_pi_trajs",
    "temperature",
    "min_std",
    "max_std",
    "log_std_min",
    "log_std_max",
    "entropy_coef",
    "num_bins",
    "vmin",
    "vmax",
    "plsm",
    "beta",
)
# the reference's Q ensemble leaf -> (QEnsemble's ParameterList, a view of it in the reference's layout): weights are
# stored (Q, in, out) here and (Q, out, in) there; biases and LayerNorm affines carry a broadcast dim, (Q, 1, out)
TDMPC2_Q_LEAVES = {
    "weight": ("w", lambda t: t.transpose(1, 2)),
    "bias": ("b", lambda t: t[:, 0]),
    "ln.weight": ("ln_w", lambda t: t[:, 0]),
    "ln.bias": ("ln_b", lambda t: t[:, 0]),
}


def tdmpc2_layout(reference_names) -> dict:
    """reference name -> (this repo's parameter name, a view of it in the reference's layout), README section 7:
    `_encoder.state.k` is `_encoder.k`; `_Qs.params.k.<leaf>` and `_target_Qs_params.k.<leaf>` are `_Qs` and
    `_target_Qs` QEnsembles, layer k of each list; `_dynamics`, `_reward`, `_pi` and PLSM's `_query` are the same."""
    layout = {}
    for ref in reference_names:
        if ref.startswith(("_Qs.params.", "_target_Qs_params.")):
            ensemble = "_Qs" if ref.startswith("_Qs.") else "_target_Qs"
            layer, leaf = ref.split("params.", 1)[1].split(".", 1)
            field, view = TDMPC2_Q_LEAVES[leaf]
            layout[ref] = (f"{ensemble}.{field}.{layer}", view)
        else:
            layout[ref] = (ref.replace("_encoder.state.", "_encoder."), lambda t: t)
    return layout


class TDMPC2Draws:
    """The reference's random draws in its recorded order (`draws_*_order`, e.g. "mppi_noise[1] (randn)"): each call
    of a patched function takes the next one, which must be of that function and of the shape asked for. The Q dropout
    masks (the "Bernoulli" entries) form a queue of their own: in update_pi the reference draws the masks of all 5
    members before the pair's randperm, while the script draws the pair first and runs those two members only, so a
    two-member call applies rows randperm[:2] of the mask, the pair the last randperm drew."""

    def __init__(self, draws: dict, order: list):
        self.queue, self.masks, self.pair = [], [], None
        for entry in order:
            name, kind = entry.rstrip(")").rsplit(" (", 1)
            key, _, index = name.partition("[")
            value = draws[key][int(index.rstrip("]"))] if index else draws[key]
            (self.masks if kind == "Bernoulli" else self.queue).append((name, kind, value))

    def take(self, kind: str, shape) -> torch.Tensor:
        assert self.queue, f"the script drew more than the reference: {kind} {tuple(shape)}"
        name, stored_kind, value = self.queue.pop(0)
        assert (kind, tuple(shape)) == (stored_kind, tuple(value.shape)), (
            f"draw {name}: the reference's {stored_kind} {tuple(value.shape)}, the script's {kind} {tuple(shape)}"
        )
        return value

    def randn(self, *size, dtype=None, **_) -> torch.Tensor:
        size = tuple(size[0]) if len(size) == 1 and not isinstance(size[0], int) else size
        return self.take("randn", size).to(dtype or torch.get_default_dtype())

    def randn_like(self, x: torch.Tensor, **_) -> torch.Tensor:
        return self.take("randn_like", x.shape).to(x.dtype)

    def randperm(self, n: int, **_) -> torch.Tensor:
        perm = self.take("randperm", (n,))
        self.pair = perm[:2]
        return perm.clone()

    def exponential_(self, tensor: torch.Tensor, lambd: float = 1.0, **_) -> torch.Tensor:
        assert lambd == 1.0
        return tensor.copy_(self.take("exponential_", tensor.shape))

    def dropout(self, y: torch.Tensor, p: float, training: bool = True, inplace: bool = False) -> torch.Tensor:
        """y (members, N, units); a stored mask is (5, *batch, units), True keeping a unit: y * (mask / (1 - p))"""
        assert training and not inplace and self.masks, "a dropout the reference did not draw"
        name, _, mask = self.masks.pop(0)
        mask = mask.flatten(1, -2)
        mask = mask[self.pair] if len(y) < len(mask) else mask
        assert mask.shape == y.shape, f"mask {name}: {tuple(mask.shape)} for the script's {tuple(y.shape)}"
        return y * (mask.to(y.dtype) / (1 - p))

    def patch(self, mp: pytest.MonkeyPatch) -> None:
        mp.setattr(torch, "randn", self.randn)
        mp.setattr(torch, "randn_like", self.randn_like)
        mp.setattr(torch, "randperm", self.randperm)
        mp.setattr(torch.Tensor, "exponential_", lambda tensor, *a, **kw: self.exponential_(tensor, *a, **kw))
        mp.setattr(torch.nn.functional, "dropout", self.dropout)

    def assert_used_up(self) -> None:
        left = [name for name, _, _ in self.queue + self.masks]
        assert not left, f"the script drew less than the reference; left: {left}"


class TDMPC2FixtureBuffer:
    """The stored batch as tdmpc2_plsm.ReplayBuffer.sample returns it: obs (H+1, B, obs), action (H, B, A), reward
    (H, B, 1). The reference's `terminated` is all zero (no termination head, `episodic` false), as DMC's is."""

    def __init__(self, batch: dict):
        assert not batch["terminated"].any()
        self.batch = batch["obs"], batch["action"], batch["reward"]

    def sample(self, batch_size: int):
        assert batch_size == self.batch[0].shape[1]
        return self.batch


def tdmpc2_args(cfg: dict) -> T2.Args:
    assert not cfg["episodic"] and not cfg["multitask"] and cfg["obs"] == "state" and not cfg["compile"]
    assert cfg["termination_coef"] == 1 and cfg["task_dim"] == 0  # unused: no termination head, one task
    return T2.resolve_defaults(T2.Args(**{k: cfg[k] for k in TDMPC2_ARGS}, learning_rate=cfg["lr"]))


def run_tdmpc2_fixture(fx: dict) -> dict:
    """The script's plan() at the reference parameters, then its update() on the stored batch, both with the stored
    draws. Returns what they computed, recorded from outside."""
    cfg, out = fx["config"], fx["outputs"]
    args = tdmpc2_args(cfg)
    torch.manual_seed(0)  # the init is overwritten below; seeded only so that nothing depends on the global RNG
    model = T2.WorldModel(cfg["obs_dim"], cfg["action_dim"], args).double()
    state = {**fx["reference_params"], **fx["target_params"]}
    layout = tdmpc2_layout(state)
    load_told(model, state, layout)
    scale = T2.RunningScale(args.tau).double()
    scale.value.copy_(out["scale_before"])  # the fixture's 1.25, so that the clamp at 1 hides nothing
    optim, pi_optim = T2.make_optimizers(model, args)
    names = {p: n for n, p in model.named_parameters()}
    rec = {
        "args": args,
        "model": model,
        "layout": layout,
        "optim": optim,
        "pi_optim": pi_optim,
        "scale": scale,
        "values": [],
        "clips": [],
    }

    def value_fn(*a):  # the plan's value estimate, one call per MPPI iteration
        rec["values"].append(T2.estimate_value(*a))
        return rec["values"][-1]

    real_clip = torch.nn.utils.clip_grad_norm_

    def recording_clip(parameters, max_norm, *a, **kw):  # the gradients and norm before clipping
        parameters = list(parameters)
        without = [n for n, p in model.named_parameters() if p.grad is None and not n.startswith("_target_Qs.")]
        grads = {names[p]: p.grad.clone() for p in parameters}
        rec["clips"].append({"grads": grads, "without_grad": without, "norm": real_clip(parameters, max_norm, *a, **kw)})
        return rec["clips"][-1]["norm"]

    plan_in = fx["plan"]
    assert plan_in["t0"] is False and plan_in["eval_mode"] is False  # warm start from prev_mean; the action noise on
    codes = {
        "plan": T2.plan.__wrapped__.__code__,
        "model_loss": T2.model_loss.__code__,
        "policy_loss": T2.policy_loss.__code__,
        "scale_update": T2.RunningScale.update.__code__,
    }
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch.nn.utils, "clip_grad_norm_", recording_clip)
        for part in ("plan", "update"):
            draws = TDMPC2Draws(fx[f"draws_{part}"], fx[f"draws_{part}_order"])
            with mp.context() as draw_mp, locals_of(codes) as seen:
                draws.patch(draw_mp)
                if part == "plan":
                    rec["action"], rec["mean"], _ = T2.plan(
                        model, plan_in["obs"][0], plan_in["prev_mean"], args, False, value_fn=value_fn
                    )
                else:
                    rec["stats"] = T2.update(model, optim, pi_optim, scale, TDMPC2FixtureBuffer(fx["batch"]), args)
            draws.assert_used_up()
            rec.update({k: v for k, v in seen.items() if v})
    return rec


def tdmpc2_pairs_by_group(fx: dict, rec: dict) -> dict:
    """{group: {name: (project, reference)}} for every stored tensor output (the README's `plan` and `outputs`)."""
    out, ref_plan, args = fx["outputs"], fx["plan"], rec["args"]
    P, L, terms = rec["plan"], rec["model_loss"], rec["model_loss"]["terms"]
    groups = {}
    groups["plan"] = {
        "pi_actions": (P["pi_actions"], ref_plan["pi_actions"]),
        "values": (torch.stack(rec["values"]), ref_plan["values"]),
        "actions_last_iteration": (P["actions"], ref_plan["actions_last_iteration"]),
        "elite_value": (P["elite_value"], ref_plan["elite_value"][:, 0]),
        "elite_actions": (P["elite_actions"], ref_plan["elite_actions"]),
        "score": (P["score"], ref_plan["score"][:, 0]),
        "mean": (rec["mean"], ref_plan["mean"]),
        "prev_mean_after": (rec["mean"], ref_plan["prev_mean_after"]),  # plan() hands back the warm start's mean
        "std": (P["std"], ref_plan["std"]),
        "action_before_noise": (P["elite_actions"][0, tdmpc2_chosen_elite(P)], ref_plan["action_before_noise"]),
        "std0_used_for_noise": (P["std"][0], ref_plan["std0_used_for_noise"]),
        "action": (rec["action"], ref_plan["action"]),
    }
    total = L["total"]
    groups["losses"] = {
        "consistency_loss": (terms["consistency_loss"], out["consistency_loss"]),
        "reward_loss": (terms["reward_loss"], out["reward_loss"]),
        "value_loss": (terms["value_loss"], out["value_loss"]),
        # the reference's total_loss is without the PLSM term, which its backward added (README section 7)
        "total_loss": (total - args.beta * terms["plsm_reg"] if args.plsm else total, out["total_loss"]),
        "td_target": (L["td"], out["td_target"]),
        "next_z": (L["next_z"], out["next_z"]),
        "zs": (torch.stack(L["zs"]), out["zs"]),
        "q_logits": (L["qs"], out["q_logits"]),
        "reward_logits": (L["reward_logits"], out["reward_logits"]),
        "pi_loss": (rec["stats"]["pi_loss"], out["pi_loss"]),
        "pi_q_scaled": (rec["policy_loss"]["qs"], out["pi_q_scaled"]),  # Q / S, after the scale's update
        "scale_update_input": (rec["scale_update"]["x"], out["scale_update_input"]),
        "scale_update_percentiles": (rec["scale_update"]["p"], out["scale_update_percentiles"]),
        "scale_after": (rec["scale"].value, out["scale_after"]),
        "pi_scale (returned)": (rec["stats"]["pi_scale"], out["reference_return"]["pi_scale"]),
        # the script logs the scaled entropy as pi_entropy (docs/tdmpc2_plsm.md)
        "pi_scaled_entropy (returned)": (rec["stats"]["pi_entropy"], out["reference_return"]["pi_scaled_entropy"]),
    }
    if args.plsm:  # PLSM:
        groups["losses"].update(
            {
                "plsm_loss": (terms["plsm_reg"], out["plsm_loss"]),
                "total_loss_with_plsm": (total, out["total_loss_with_plsm"]),
                "hs": (torch.stack(L["hs"]), out["hs"]),
            }
        )
    (model_clip, pi_clip), layout = rec["clips"], rec["layout"]
    grads = in_reference_layout(model_clip["grads"], {r: v for r, v in layout.items() if v[0] in model_clip["grads"]})
    groups["model_grads"] = {f"grad {n}": (grads[n], g) for n, g in out["grads"].items()}
    groups["model_grads"]["grad_norm"] = (rec["stats"]["grad_norm"], out["grad_norm"])
    groups["pi_grads"] = {f"pi_grad {n}": (pi_clip["grads"][n], g) for n, g in out["pi_grads"].items()}
    groups["pi_grads"]["pi_grad_norm"] = (pi_clip["norm"], out["pi_grad_norm"])
    after = in_reference_layout(dict(rec["model"].named_parameters()), layout)
    groups["params_after_update"] = {n: (after[n], p) for n, p in out["params_after_update"].items()}
    groups["target_after_update"] = {n: (after[n], p) for n, p in out["target_after_update"].items()}
    return groups


def tdmpc2_chosen_elite(plan_locals: dict) -> torch.Tensor:
    """the elite plan() took: its Gumbel-max over the last iteration's scores, from the draws it made"""
    return (plan_locals["score"].log() + plan_locals["gumbel"]).argmax()


TDMPC2_GROUPS = ["plan", "losses", "model_grads", "pi_grads", "params_after_update", "target_after_update"]


@pytest.fixture(scope="module", params=[False, True], ids=["tdmpc2", "tdmpc2-plsm"])
def tdmpc2_update(request):
    fx = load(TDMPC2_FIXTURES[request.param])
    rec = run_tdmpc2_fixture(fx)
    return TDMPC2_FIXTURES[request.param], fx, rec, tdmpc2_pairs_by_group(fx, rec)


def test_tdmpc2_fixture_setup(tdmpc2_update):
    """The reference's optimiser groups are the script's, the plan picks the reference's elites and elite exactly, the
    model loss reaches every parameter but π's, and every stored output is compared below."""
    name, fx, rec, groups = tdmpc2_update
    assert fx["commit"].startswith("e9f5932") and fx["config"]["plsm"] == rec["args"].plsm
    layout, out = rec["layout"], fx["outputs"]
    ours = {n: ref for ref, (n, _) in layout.items()}
    params = {p: n for n, p in rec["model"].named_parameters()}
    for optim, ref in ((rec["optim"], fx["optimizer"]["model"]), (rec["pi_optim"], fx["optimizer"]["pi"])):
        assert {k: optim.defaults[k] for k in ("betas", "eps", "weight_decay")} == {
            k: ref["defaults"][k] for k in ("betas", "eps", "weight_decay")
        }
        lrs = {ours[params[p]]: g["lr"] for g in optim.param_groups for p in g["params"]}
        assert lrs == {n: g["lr"] for g in ref["groups"] for n in g["params"]}, f"{name}: optimiser groups differ"
    P = rec["plan"]
    assert torch.equal(P["elite_idx"], fx["plan"]["elite_idxs"]), f"{name}: elites {P['elite_idx']}"
    assert tdmpc2_chosen_elite(P) == fx["plan"]["rand_idx"], f"{name}: chosen elite {tdmpc2_chosen_elite(P)}"
    model_clip, pi_clip = rec["clips"]
    assert sorted(ours[n] for n in model_clip["without_grad"]) == sorted(out["params_without_grad"])
    clip = rec["args"].grad_clip_norm
    assert (model_clip["norm"] > clip, pi_clip["norm"] > clip) == (out["model_clip_active"], out["pi_clip_active"])
    assert out["termination_loss"] == 0  # no termination head (`episodic` false): the script has none
    checked = {n.removeprefix("grad ").removeprefix("pi_grad ") for pairs in groups.values() for n in pairs}
    tensors = {k for k, v in {**out, **fx["plan"]}.items() if isinstance(v, torch.Tensor)}
    exact = {"elite_idxs", "rand_idx", "termination_loss", "obs", "prev_mean", "scale_before"}  # asserted above; inputs
    assert tensors - exact <= checked, f"{name}: outputs not compared: {tensors - exact - checked}"
    assert set(out["grads"]) | set(out["pi_grads"]) <= checked and len(out["grads"]) == (48 if rec["args"].plsm else 40)
    assert set(out["params_after_update"]) | set(out["target_after_update"]) == set(layout)


@pytest.mark.parametrize("group", TDMPC2_GROUPS)
def test_tdmpc2_matches_reference(tdmpc2_update, group):
    """Each group of the reference's numbers, at the README's 1e-10 relative (float64)."""
    name, _, _, groups = tdmpc2_update
    compare(groups[group], TDMPC2_TOL, f"{name} {group}")


# ---------------------------------------------------------------------------------------------------------------------
# SPR (mila-iqia/spr + rlpyt at SPR's pin), one optimize_agent update, float32
#
# SPR against its reference fixture, tests/data/spr_update.pt (README section 2): one `optimize_agent` update of
# mila-iqia/spr + rlpyt, float32, tiny head (hidden 2), augmentation off. spr_plsm.py --no-plsm, loaded with the
# reference parameters and noise and fed the stored batch, runs its own `update()` once; every stored output is then
# compared at the README's tolerance, 1e-5 relative per tensor.
#
# The run goes through `update()` itself, with four things swapped from outside the script: the augmentation becomes
# the reference's `--augmentation none` (obs / 255 only); `head.reset_noise()` loads the stored online epsilons instead
# of drawing; `clip_grad_norm_` records the pre-clip gradients and norms before clipping; a profile hook reads the
# locals of `compute_losses` when it returns (the per-sample terms, as the fixture's generator read the reference's).
# ---------------------------------------------------------------------------------------------------------------------
SPR_TOL = 1e-5  # README "Tolerances": float32, 1e-5 relative per tensor
SPR_GRAD_TOL = 1e-4  # gradients: sums over the batch, whose rounding depends on the CPU's vector kernels (see test)

# Reference module (src/models.py SPRCatDqnModel) -> this repo's SPRModel. The leaf names below a module (weight, bias,
# weight_mu, weight_sigma, weight_epsilon, bias_*, running_mean, running_var, num_batches_tracked) are the same.
SPR_MODULES = {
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
SPR_NO_COUNTERPART = ("head.advantage_bias",)


def spr_repo_name(ref_name: str) -> str:
    module, _, leaf = ref_name.rpartition(".")
    return f"{SPR_MODULES[module]}.{leaf}"


def spr_args(cfg: dict) -> S.Args:
    """The script's Args for the fixture's config; the rest of the reference config is the script's fixed design."""
    assert cfg["dueling"] and cfg["double_dqn"] and cfg["renormalize"] and cfg["classifier"] == "q_l1"
    assert cfg["q_l1_type"] == ["value", "advantage"] and cfg["final_classifier"] == "linear" and cfg["norm_type"] == "bn"
    assert cfg["dynamics_blocks"] == 0 and cfg["residual_tm"] == 0 and cfg["augmentation"] == ["none"]
    assert cfg["t0_spr_loss_weight"] == cfg["reward_loss_weight"] == cfg["model_rl_weight"] == 0  # terms the repo drops
    return S.Args(
        env="Breakout",
        plsm=False,
        batch_size=cfg["batch_size"],
        hidden_size=cfg["dqn_hidden_size"],
        jumps=cfg["jumps"],
        n_step=cfg["n_step"],
        gamma=cfg["discount"],
        n_atoms=cfg["n_atoms"],
        v_min=cfg["v_min"],
        v_max=cfg["v_max"],
        noisy_std=cfg["noisy_nets_std"],
        spr_weight=cfg["model_spr_weight"],
        momentum_tau=cfg["momentum_tau"],
        clip_grad_norm=cfg["clip_grad_norm"],
        learning_rate=cfg["optimizer"]["lr"],
        adam_eps=cfg["optimizer"]["eps"],
        pri_alpha=cfg["pri_alpha"],
        pri_beta0=cfg["pri_beta"],
    )


def run_spr_fixture(spr_fx: dict, mutate=None) -> dict:
    """Build spr_plsm's model and targets from the fixture and run the script's `update()` once on the stored batch.
    `mutate(mp, model, learner)` may break one thing first (the mutation check); it gets the MonkeyPatch."""
    args = spr_args(spr_fx["config"])
    torch.manual_seed(0)  # the init is overwritten below; seeded only so that nothing depends on the global RNG
    model = S.SPRModel(spr_fx["config"]["num_actions"], args)
    ref_state = {**spr_fx["reference_params"], **spr_fx["reference_buffers"]}
    # strict: the mapping covers every parameter and buffer of the repo's model, online noise and BN stats included
    model.load_state_dict({spr_repo_name(k): v for k, v in ref_state.items() if k not in SPR_NO_COUNTERPART})
    # as the script's main builds them; at the reference's first update both targets equal the online net, and only
    # the Q target's NoisyNet epsilons differ
    target_q, spr_target = copy.deepcopy(model.qnet), copy.deepcopy(model.qnet)
    for p in (*target_q.parameters(), *spr_target.parameters()):
        p.requires_grad_(False)
    for k, v in spr_fx["target_noise"].items():
        target_q.get_buffer(spr_repo_name(k).removeprefix("qnet.")).copy_(v)
    q_pairs, spr_pairs = S.target_pairs(model, target_q, spr_target)
    learner = {"target_q": target_q, "spr_target": spr_target, "q_pairs": q_pairs, "spr_pairs": spr_pairs}
    optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=args.adam_eps, fused=True)
    support, cpu = torch.linspace(args.v_min, args.v_max, args.n_atoms), torch.device("cpu")
    b = spr_fx["batch"]
    np_batch = {
        "idx": b["T_idxs"].numpy(),
        "obs": b["obs"].numpy(),
        "next_obs": b["next_obs"].numpy(),
        "actions": b["actions"].numpy(),
        "dones": b["dones"].numpy().astype(np.float32),
        "returns": b["returns"].numpy(),
        "done_n": b["done_n"].numpy().astype(np.float32),
        "weights": b["is_weights"].numpy(),
    }
    names = {p: n for n, p in model.named_parameters()}
    out = {
        "model_before": copy.deepcopy(model),
        "model": model,
        "learner": learner,
        "noise_draws": 0,
        "clip_calls": [],
        "spr_loss": [],
    }
    real_clip, real_spr_loss = torch.nn.utils.clip_grad_norm_, S.spr_loss

    def online_noise():  # the epsilons the reference's head.reset_noise() drew under noise_seed
        out["noise_draws"] += 1
        for k, v in spr_fx["reference_buffers"].items():
            if k.endswith("_epsilon"):
                model.get_buffer(spr_repo_name(k)).copy_(v)

    def recording_clip(parameters, max_norm, *a, **kw):
        parameters = list(parameters)
        if not out["clip_calls"]:  # the first clip: every gradient is still the raw d total / d theta
            out["grads"] = {names[p]: p.grad.clone() for p in model.parameters() if p.grad is not None}
        norm = real_clip(parameters, max_norm, *a, **kw)
        out["clip_calls"].append(
            (
                [names[p] for p in parameters],
                norm,
                torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in parameters])),
            )
        )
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
def spr_fx():
    return load("spr_update.pt")


@pytest.fixture(scope="module")
def spr_run(spr_fx):
    return run_spr_fixture(spr_fx)


def c51_pairs(spr_run: dict, ref: dict) -> dict:
    L = spr_run["locals"]
    return {
        "c51_loss_per_sample": (L["ce"], ref["c51_loss_per_sample"]),
        "kl_priorities": (L["kl"], ref["kl_priorities"]),
        "priorities_to_buffer": (torch.from_numpy(spr_run["priorities"]), ref["priorities_to_buffer"]),
        "c51_loss_weighted_mean": (torch.tensor(spr_run["values"]["td"]), ref["c51_loss_weighted_mean"]),
    }


def spr_pairs(spr_run: dict, ref: dict) -> dict:
    """The SPR outputs for k = 1..K. Row 0 of the reference's per-step tensors is the t0 term, which has weight 0 in
    the reference config and which this repo does not compute; test_spr_fixture_t0_term checks it separately."""
    L, K, w = spr_run["locals"], spr_run["args"].jumps, spr_run["args"].spr_weight
    masked = ref["spr_loss_per_step_unmasked"][1:] * ref["nonterminals"][1:]  # (K, B)
    pairs = {
        "spr_loss_per_step_unmasked[1:]": (spr_run["spr_loss"][0].T, ref["spr_loss_per_step_unmasked"][1:]),
        "nonterminals[1:]": (L["nonterminal"].T, ref["nonterminals"][1:]),
        "spr_loss_per_sample": (L["spr_k"].mean(1), ref["spr_loss_per_sample"]),
        "model_spr_loss_weighted_mean": (torch.tensor(spr_run["values"]["spr"] / w), ref["model_spr_loss_weighted_mean"]),
        "total_loss": (torch.tensor(spr_run["values"]["total"]), ref["total_loss"]),
    }
    for k in range(1, K + 1):  # the logged per-step values: the batch mean of the masked row k, no IS weights
        pairs[f"spr_step{k} (logged)"] = (torch.tensor(spr_run["values"][f"spr_step{k}"]), masked[k - 1].mean())
    return pairs


def spr_grad_pairs(spr_run: dict, ref: dict) -> dict:
    return {k: (spr_run["grads"][spr_repo_name(k)], g) for k, g in ref["grads"].items() if k not in SPR_NO_COUNTERPART}


def spr_norm_pairs(spr_run: dict, ref: dict) -> dict:
    (_, stem, _), (_, dynamics, _) = spr_run["clip_calls"]
    return {"grad_norm_stem": (stem, ref["grad_norm_stem"]), "grad_norm_dynamics": (dynamics, ref["grad_norm_dynamics"])}


def test_spr_fixture_c51_loss_and_priorities(spr_fx, spr_run):
    compare(c51_pairs(spr_run, spr_fx["outputs"]), SPR_TOL, "SPR C51 and priorities")
    assert spr_run["noise_draws"] == 1  # update() drew the online noise once, through head.reset_noise(), before the loss
    # The pinned rlpyt's done_n is d_t alone, the textbook one any(d_t..d_{t+n-1}). This batch has no done in
    # d_{t+1}..d_{t+n-1}, so both rules give the stored done_n: the fixture cannot tell them apart (README section 2).
    b, n = spr_fx["batch"], spr_run["args"].n_step
    raw = b["raw_dones_t_to_t_plus_n"]
    assert torch.equal(raw[:, 0], b["done_n"]) and torch.equal(raw[:, :n].any(1), b["done_n"])


def test_spr_fixture_spr_loss_and_total(spr_fx, spr_run):
    compare(spr_pairs(spr_run, spr_fx["outputs"]), SPR_TOL, "SPR loss terms and total")
    assert len(spr_run["spr_loss"]) == 1  # one spr_loss call over all K steps


def test_spr_fixture_t0_term(spr_fx, spr_run):
    """The reference computes an SPR term at t0 (the predictor on z_0's projection against the target's projection of
    obs_t), masked by d_t and weighted 0. This repo drops it; the script's own blocks, at the update's z_0 and target
    encoder, still give the reference's row 0 and its weighted mean."""
    L, ref, w = spr_run["locals"], spr_fx["outputs"], spr_fx["batch"]["is_weights"]
    # the online blocks before the Adam step; the SPR target was copied from them before the step
    spr_target, qnet, predictor = (
        spr_run["learner"]["spr_target"],
        spr_run["model_before"].qnet,
        spr_run["model_before"].predictor,
    )
    with torch.no_grad():
        row0 = S.spr_loss(predictor(qnet.head.project(L["z0"])), spr_target.head.project(spr_target.latent(L["x0"])))
    nonterminal0 = 1 - spr_fx["batch"]["dones"][:, 0].float()  # 1 - sign(cumsum(d_t..d_t))
    compare(
        {
            "spr_loss_per_step_unmasked[0]": (row0, ref["spr_loss_per_step_unmasked"][0]),
            "nonterminals[0]": (nonterminal0, ref["nonterminals"][0]),
            "t0_spr_loss_weighted_mean": ((row0 * nonterminal0 * w).mean(), ref["t0_spr_loss_weighted_mean"]),
        },
        SPR_TOL,
        "SPR t0 term (weight 0)",
    )


def test_spr_fixture_gradients(spr_fx, spr_run):
    ref = spr_fx["outputs"]
    # The gradients are float32 sums over the batch and the pixels, so their last bits follow the CPU's vector
    # kernels: worst 4.8e-7 on an AVX-512 Intel Xeon, 1.3e-5 on an AVX2 AMD EPYC (conv0 bias, 2026-12-18); a real
    # bug moves them by more (the online net as the C51 target: 22 of 30 beyond 1e-4, conv0's weight by 1.5e-3).
    compare(spr_grad_pairs(spr_run, ref), SPR_GRAD_TOL, "SPR gradients before clipping")
    model = spr_run["model"]
    mapped = {spr_repo_name(k) for k in spr_fx["reference_params"] if k not in SPR_NO_COUNTERPART}
    assert {n for n, _ in model.named_parameters()} == mapped and set(spr_run["grads"]) == mapped  # every one got a gradient
    # head.advantage_bias: the dueling mean cancels it, so its reference gradient is rounding noise (~1e-9, against
    # gradients of order 1), and leaving it out changes nothing else
    assert ref["grads"]["head.advantage_bias"].abs().max() < 1e-8 * ref["grad_norm_stem"]
    # the reference's zero-gradient reward predictor and gradient-less action embedding: no counterpart in this repo
    assert all(v == 0 for v in ref["zero_grad_params"].values()) and ref["params_without_grad"]
    assert not any(k.startswith(m) for k in (*ref["zero_grad_params"], *ref["params_without_grad"]) for m in SPR_MODULES)


def test_spr_fixture_grad_norms_and_clipping(spr_fx, spr_run):
    """Two groups clipped separately at 10, as the reference: the stem (encoder + head; the reference's also holds
    advantage_bias, whose gradient is ~1e-9) and the transition (the reference's also holds the zero reward predictor).
    The predictor is not clipped."""
    compare(spr_norm_pairs(spr_run, spr_fx["outputs"]), SPR_TOL, "SPR pre-clip grad norms")
    model, max_norm = spr_run["model"], spr_run["args"].clip_grad_norm
    (stem_names, _, stem_after), (dyn_names, _, dyn_after) = spr_run["clip_calls"]
    assert stem_names == [f"qnet.{n}" for n, _ in model.qnet.named_parameters()]
    assert dyn_names == [f"transition.{n}" for n, _ in model.transition.named_parameters()]
    assert spr_fx["outputs"]["grad_norm_stem"] > max_norm and spr_fx["outputs"]["grad_norm_dynamics"] > max_norm
    assert rel_diff(stem_after, torch.tensor(max_norm)) < SPR_TOL and rel_diff(dyn_after, torch.tensor(max_norm)) < SPR_TOL
    compare(
        {
            f"predictor.{n} (after the step)": (p.grad, spr_fx["outputs"]["grads"][f"global_final_classifier.0.{n}"])
            for n, p in model.predictor.named_parameters()
        },
        SPR_TOL,
        "SPR predictor gradients, unclipped",
    )


# ---------------------------------------------------------------------------------------------------------------------
# RePo (zchuning/repo @ c6c813f), one train_dynamics + train_actor_critic iteration, float64
#
# RePo reference fixtures (tests/data/README.md, section 3): repo_plsm.py's own modules, loaded with zchuning/repo's
# parameters and fed its stored batch and Gaussian draws, run one training iteration (model, dual, actor, value) and
# must reproduce every number the reference computed, at 1e-12 relative in float64.
#
# The training iteration is not copied here: the body of the script's own training loop (the `for _ in
# range(args.train_steps)` block under `if __name__ == "__main__":`) is taken from the script's source and run once,
# so the order of operations under test is the script's (model Adam step, dual step, imagination with the updated
# model, actor step, value step). Only its inputs are replaced: the replay buffer hands out the fixture's batch,
# `preprocess` is the fixture's float32 look-up table, and `torch.randn_like` / `torch.randn` return the stored draws.
# ---------------------------------------------------------------------------------------------------------------------
REPO_FIXTURES = ["repo_update.pt", "repo_plsm_update.pt"]
REPO_TOL = 1e-12  # the README's tolerance for both RePo fixtures (this check measured 0 to 5e-16)

# reference module -> (project module, its path inside it); parameter names (weight, bias, weight_ih, ...) are shared
REPO_MAPPING = {
    **{f"encoder.conv{i}": ("wm", f"encoder.convs.{2 * (i - 1)}") for i in range(1, 5)},
    "transition_model.fc_embed_state_action": ("wm", "rssm.fc_input"),
    "transition_model.rnn": ("wm", "rssm.gru"),
    "transition_model.fc_embed_belief_prior": ("wm", "rssm.fc_prior.0"),
    "transition_model.fc_state_prior": ("wm", "rssm.fc_prior.2"),
    "transition_model.fc_embed_belief_posterior": ("wm", "rssm.fc_posterior.0"),
    "transition_model.fc_state_posterior": ("wm", "rssm.fc_posterior.2"),
    "transition_model.query.0": ("wm", "rssm.query.0"),  # PLSM: h = query([s, a])
    "transition_model.query.2": ("wm", "rssm.query.2"),  # PLSM:
    **{f"reward_model.fc{i}": ("wm", f"reward.{2 * (i - 1)}") for i in range(1, 5)},
    **{f"value_model.fc{i}": ("value", str(2 * (i - 1))) for i in range(1, 5)},
    **{f"actor_model.fc{i}": ("actor", f"net.{2 * (i - 1)}") for i in range(1, 6)},
}

# the reference's config key -> the project's Args field, for settings the project must take at their defaults
REPO_DEFAULTS = {
    "gamma": "gamma",
    "gae_lambda": "gae_lambda",
    "action_ent_coef": "action_entropy",
    "target_kl": "target_kl",
    "kl_alpha": "kl_balance",
    "init_beta": "init_lagrange",
    "beta_lr": "lagrange_lr",
    "model_lr": "model_lr",
    "actor_lr": "actor_lr",
    "value_lr": "value_lr",
    "grad_clip_norm": "grad_clip",
}


def repo_project_name(ref_name: str) -> tuple[str, str]:
    module, param = ref_name.rsplit(".", 1)
    owner, path = REPO_MAPPING[module]
    return owner, f"{path}.{param}"


def repo_reference_params(fx: dict) -> dict:
    """Every reference parameter in float64; the encoder is stored as int8 * 2^e (exact in float32 and float64)."""
    encoder = {f"encoder.{n}": q.double() * 2.0 ** fx["encoder_exp2"][n] for n, q in fx["encoder_int8"].items()}
    return {**fx["reference_params"], **encoder}


def repo_args(cfg: dict) -> repo_plsm.Args:
    """The README's mapping: the fixture's sizes; every other training setting at the project's defaults."""
    plsm = {"beta": cfg["beta"], "query_dim": cfg["query_dim"]} if cfg["plsm"] else {}
    args = repo_plsm.Args(
        plsm=cfg["plsm"],
        batch_size=cfg["batch_size"],
        chunk_length=cfg["chunk_size"],
        deter_size=cfg["belief_size"],
        stoch_size=cfg["state_size"],
        hidden_size=cfg["hidden_size"],
        horizon=cfg["horizon"],
        **plsm,
    )
    assert cfg["embedding_size"] == 1024 and cfg["latent_ent_coef"] == 0 and cfg["min_std"] == 0.1
    assert cfg["kl_alpha"] == cfg["prior_train_steps"] / (cfg["prior_train_steps"] + 1)
    return args


def repo_training_loop_body():
    """The script's training-loop body, compiled from its source with the script's file name and line numbers, to run
    once: the `for _ in range(args.train_steps)` loop with range(1)."""
    source = Path(inspect.getsourcefile(repo_plsm)).read_text()
    loops = [
        node
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.For) and ast.unparse(node.iter) == "range(args.train_steps)"
    ]
    assert len(loops) == 1, "repo_plsm.py no longer has exactly one `for _ in range(args.train_steps)` training loop"
    loop = loops[0]
    loop.iter = ast.copy_location(ast.parse("range(1)", mode="eval").body, loop.iter)
    return compile(ast.fix_missing_locations(ast.Module(body=[loop], type_ignores=[])), repo_plsm.__file__, "exec")


class RepoFixtureBuffer:
    """Stands in for the replay buffer: hands out the fixture's time-major batch as the buffer would (numpy)."""

    def __init__(self, batch: dict):
        self.batch = batch

    def sample(self, batch_size: int, length: int) -> tuple:
        b = self.batch
        assert (length, batch_size) == tuple(b["actions"].shape[:2]), "the loop asked for another batch shape"
        return b["obs"].numpy(), b["actions"].numpy(), b["rewards"].numpy(), b["dones"].numpy()


class NoiseQueue:
    """The reference's Gaussian draws in its order, for torch.randn_like / torch.randn. The project does not draw
    RePo's unused observe prior sample, so those entries are skipped; every other draw must have the stored shape."""

    def __init__(self, fx: dict):
        noise = fx["noise"]
        self.draws = [
            (f"{key}[{step}]", noise[key] if noise[key].dim() == len(shape) else noise[key][step])
            for key, step, _, shape in fx["noise_draw_order"]
            if key != "observe_prior_unused"
        ]

    def randn_like(self, like: torch.Tensor, **_) -> torch.Tensor:
        return self.next(like.shape, like.dtype)

    def randn(self, *size, dtype=None, **_) -> torch.Tensor:
        size = tuple(size[0]) if len(size) == 1 and not isinstance(size[0], int) else size
        return self.next(torch.Size(size), dtype or torch.get_default_dtype())

    def next(self, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
        assert self.draws, "the script drew more Gaussian noise than the reference"
        name, eps = self.draws.pop(0)
        assert eps.shape == shape, f"draw {name}: the script asked for {tuple(shape)}, the reference drew {tuple(eps.shape)}"
        return eps.to(dtype)  # float16 values: exact in float64


def run_repo_fixture(fx: dict, mutate=None) -> dict:
    """One training iteration of the script on the fixture. Returns what it computed, recorded from outside: the loop
    body's locals, the observe / imagination / head outputs (wrappers and forward hooks), the pre-clip norms and the
    gradients. `mutate(namespace, monkeypatch)` may break something first (the mutation check)."""
    args = repo_args(fx["config"])
    action_dim = fx["config"]["action_dim"]
    modules = {
        "wm": repo_plsm.WorldModel(args, action_dim),
        "actor": repo_plsm.Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim),
        "value": repo_plsm.mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1),
    }
    states = {owner: {} for owner in modules}
    for ref_name, p in repo_reference_params(fx).items():
        owner, name = repo_project_name(ref_name)
        states[owner][name] = p
    for owner, m in modules.items():
        m.double().load_state_dict(states[owner])  # strict: every project parameter comes from the reference
    wm, actor, value = modules["wm"], modules["actor"], modules["value"]

    rec = {"norms": []}
    lut = fx["batch"]["obs_lut"]

    def model_losses(wm, *a, **kw):  # records the embeddings (with their gradient) and observe's outputs
        def keep_embeds(_, __, out):
            out.retain_grad()
            rec["embeds"] = out

        def observe(*oa, **okw):
            rec["post"] = observe_fn(*oa, **okw)
            return rec["post"]

        observe_fn, hook = wm.rssm.observe, wm.encoder.register_forward_hook(keep_embeds)
        wm.rssm.observe = observe
        try:
            return repo_plsm.model_losses(wm, *a, **kw)
        finally:
            hook.remove()
            del wm.rssm.observe

    def behaviour_losses(wm, actor, value, *a, **kw):  # records imagination, the heads and the λ-returns
        heads = {"prior": [], "reward": [], "value": []}
        hooks = [
            m.register_forward_hook(lambda _, __, out, k=k: heads[k].append(out))
            for k, m in (("prior", wm.rssm.fc_prior), ("reward", wm.reward), ("value", value))
        ]
        imagine_fn = wm.rssm.imagine

        def imagine(*ia, **ikw):
            rec["imag"] = imagine_fn(*ia, **ikw)
            return rec["imag"]

        wm.rssm.imagine = imagine
        try:
            out = repo_plsm.behaviour_losses(wm, actor, value, *a, **kw)
        finally:
            for h in hooks:
                h.remove()
            del wm.rssm.imagine
        rec["heads"] = heads
        return out

    def lambda_return(*a, **kw):
        rec["returns"] = lambda_return_fn(*a, **kw)
        return rec["returns"]

    def clip_grad_norm_(*a, **kw):  # the pre-clip total norm, which the loop does not keep
        rec["norms"].append(clip_fn(*a, **kw))
        return rec["norms"][-1]

    namespace = {
        **vars(repo_plsm),
        "args": args,
        "device": torch.device("cpu"),
        "buffer": RepoFixtureBuffer(fx["batch"]),
        "writer": None,
        "global_step": 0,
        "skipped": 0,
        "sums": {},
        "count": 0,
        **modules,
    }
    lambda_return_fn, clip_fn = repo_plsm.lambda_return, nn.utils.clip_grad_norm_
    noise = NoiseQueue(fx)
    dtype = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # the fixture's change 1: everything in float64
    try:
        with pytest.MonkeyPatch.context() as mp:
            # the script's optimisers, made as in its `__main__`; log λ in float64 (the fixture's change 2)
            namespace["model_opt"] = torch.optim.Adam(wm.parameters(), lr=args.model_lr)
            namespace["actor_opt"] = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
            namespace["value_opt"] = torch.optim.Adam(value.parameters(), lr=args.value_lr)
            log_lagrange = torch.tensor(math.log(args.init_lagrange), requires_grad=True)
            namespace["log_lagrange"] = log_lagrange
            namespace["lagrange_opt"] = torch.optim.Adam([log_lagrange], lr=args.lagrange_lr)
            rec["log_lagrange_before"] = log_lagrange.detach().clone()
            mp.setattr(repo_plsm, "preprocess", lambda obs: lut[obs.long()])  # the reference's float32 preprocess
            mp.setattr(repo_plsm, "lambda_return", lambda_return)
            mp.setattr(torch, "randn_like", noise.randn_like)
            mp.setattr(torch, "randn", noise.randn)
            mp.setattr(nn.utils, "clip_grad_norm_", clip_grad_norm_)
            namespace.update(model_losses=model_losses, behaviour_losses=behaviour_losses)  # recorders around the script's
            if mutate is not None:
                mutate(namespace, mp)
            exec(repo_training_loop_body(), namespace)
    finally:
        torch.set_default_dtype(dtype)
    assert not noise.draws, f"the script drew fewer Gaussian tensors than the reference; left: {[n for n, _ in noise.draws]}"
    assert namespace["count"] == 1, "the training step was skipped"
    rec.update({k: namespace[k] for k in ("terms", "stats", "model_loss", "lagrange_loss", "behaviour", "log_lagrange")})
    # each group's backward is the last to write its parameters' .grad, and the Adam steps leave .grad as it was
    rec["grads"] = {
        ref_name: modules[owner].get_parameter(name).grad
        for ref_name, (owner, name) in ((r, repo_project_name(r)) for r in repo_reference_params(fx))
    }
    rec["args"], rec["modules"] = args, modules
    return rec


def repo_pairs_by_group(fx: dict, rec: dict) -> dict:
    """{group: {name: (project, reference)}} for every stored output (the README's `outputs`, `grads`,
    `encoder_grad_samples`, `grad_norms_per_param`)."""
    out, args, terms, stats, post = fx["outputs"], rec["args"], rec["terms"], rec["stats"], rec["post"]
    T, B = fx["batch"]["actions"].shape[:2]
    kl_args = (post["post_mean"], post["post_std"], post["prior_mean"], post["prior_std"])
    groups = {}
    groups["losses"] = {
        "reward_loss": terms["reward_loss"],
        "kl_prior": repo_plsm.balanced_kl(*kl_args, 1.0),  # the script's balanced KL at α = 1 and 0: each side alone
        "kl_post": repo_plsm.balanced_kl(*kl_args, 0.0),
        "kl_alpha": torch.tensor(args.kl_balance),
        "kl_div": stats["kl_div"],
        "kl_viol": stats["kl_div"] - args.target_kl,
        "kl_loss": terms["kl_loss"],
        "model_loss_without_probe": rec["model_loss"],
        "dual_loss": rec["lagrange_loss"],
        "log_lagrange_before": rec["log_lagrange_before"],
        "lagrange_before": rec["log_lagrange_before"].exp(),
        "log_lagrange_after": rec["log_lagrange"],
        "lagrange_after": rec["log_lagrange"].exp(),
    }
    if args.plsm:  # PLSM:
        groups["losses"]["plsm_reg"] = terms["plsm_reg"]
    embeds = rec["embeds"].view(T - 1, B, -1)
    groups["observe"] = {
        "beliefs": post["belief"],
        "posterior_states": post["state"],
        "posterior_means": post["post_mean"],
        "posterior_std_devs": post["post_std"],
        "prior_means": post["prior_mean"],
        "prior_std_devs": post["prior_std"],
        "embeds": embeds[..., :64],
        "embed_grad": rec["embeds"].grad.view(T - 1, B, -1),
    }
    if args.plsm:  # PLSM:
        groups["observe"]["h"] = post["h"]

    model_norm, actor_norm, value_norm = rec["norms"]
    norms = {"model": model_norm, "actor": actor_norm, "value": value_norm}
    owners = {"wm": "model", "actor": "actor", "value": "value"}
    for g in norms:
        groups[f"{g}_grads"] = {f"{g}_grad_norm": norms[g]}
    for name in fx["grads"]:
        groups[f"{owners[repo_project_name(name)[0]]}_grads"][name] = rec["grads"][name]
    for name, sample in fx["encoder_grad_samples"].items():
        groups["model_grads"][f"{name}[sampled]"] = rec["grads"][name].flatten()[sample["flat_index"].long()]
    for name in fx["grad_norms_per_param"]:
        groups[f"{owners[repo_project_name(name)[0]]}_grads"][f"|{name}|"] = rec["grads"][name].norm()

    imag_belief, imag_state = rec["imag"]
    heads = rec["heads"]
    prior_mean, prior_std = repo_plsm.RSSM.gaussian(torch.stack(heads["prior"]))
    groups["imagination"] = {
        "imag_beliefs": imag_belief,
        "imag_states": imag_state,
        "imag_prior_means": prior_mean,
        "imag_prior_std_devs": prior_std,
        "imag_reward_preds": heads["reward"][0].squeeze(-1),
        "imag_value_preds": heads["value"][0].squeeze(-1),
        "lambda_returns": rec["returns"],
        "action_entropy": rec["behaviour"]["action_entropy"],
    }
    groups["actor_grads"]["actor_loss"] = rec["behaviour"]["actor_loss"]
    groups["value_grads"]["value_loss"] = rec["behaviour"]["value_loss"]

    refs = {
        **out,
        **fx["grads"],
        **{f"|{n}|": v for n, v in fx["grad_norms_per_param"].items()},
        **{f"{n}[sampled]": s["value"] for n, s in fx["encoder_grad_samples"].items()},
    }
    return {g: {name: (got, torch.as_tensor(refs[name])) for name, got in pairs.items()} for g, pairs in groups.items()}


REPO_GROUPS = ["losses", "observe", "model_grads", "imagination", "actor_grads", "value_grads"]


@pytest.fixture(scope="module", params=REPO_FIXTURES)
def repo_update(request):
    fx = load(request.param)
    rec = run_repo_fixture(fx)
    return request.param, fx, rec, repo_pairs_by_group(fx, rec)


def test_repo_fixture_setup(repo_update):
    """The fixture's settings are the project's defaults, its clip group is the project's model group, the script's
    own preprocess gives the reference's float32 look-up table, and every stored output is checked below."""
    name, fx, rec, groups = repo_update
    for key, field in REPO_DEFAULTS.items():
        assert getattr(rec["args"], field) == fx["config"][key], f"{name}: --{field} {getattr(rec['args'], field)} != {key}"
    wm_names = {ref for ref in repo_reference_params(fx) if repo_project_name(ref)[0] == "wm"}
    assert wm_names == set(fx["model_param_order"]), "the model optimiser and clip group differ from the reference's"
    assert len(list(rec["modules"]["wm"].parameters())) == len(wm_names)  # no probe decoder in the clip group
    levels = torch.arange(256).to(torch.uint8)
    assert torch.equal(repo_plsm.preprocess(levels).double(), fx["batch"]["obs_lut"])
    checked = {n for pairs in groups.values() for n in pairs}
    unused = {"probe_obs_loss_unused", "latent_entropy_unused", "reference_log"}  # no part of this repo's update
    assert set(fx["outputs"]) - unused <= checked, f"{name}: outputs not compared: {set(fx['outputs']) - unused - checked}"


@pytest.mark.parametrize("group", REPO_GROUPS)
def test_repo_matches_reference(repo_update, group):
    """Each group of the reference's numbers, at the README's 1e-12 relative (float64)."""
    name, _, _, groups = repo_update
    compare(groups[group], REPO_TOL, f"{name} {group}")


# ---------------------------------------------------------------------------------------------------------------------
# c-swm (tkipf/c-swm @ e944b24): one ContrastiveSWM.contrastive_loss step (shapes, 5 objects, small extractor), float64,
# and eval.py's ranking at horizon 1 (float32). cwm_plsm.py --arch slots --no-plsm is C-SWM as c-swm's train.py runs it.
# ---------------------------------------------------------------------------------------------------------------------
CSWM_TOL = 1e-12  # tests/data/README.md: float64
CSWM_CHANNELS = 4  # the fixture's extractor has hidden_dim // 16 = 4 channels; cwm_plsm.py's small extractor has 32


def cswm_layout(K: int, D: int, hidden: int, slot_actions: int) -> dict:
    """reference name -> (this repo's parameter or buffer name, the index of the reference's part of it).

    The same index reads the reference's values out of ours and writes them in. cwm_plsm.py's small extractor has 32
    channels to the fixture's 4: the reference fills channels 0..3, and the rest are zero convolutions (BatchNorm 1 / 0),
    which give exactly 0 after the BatchNorm. c-swm's node MLP reads [z_i, a_i, m_i]; ours reads [z_i, m_i, a_i], so
    its first weight's columns are permuted."""
    c, every = slice(0, CSWM_CHANNELS), slice(None)
    node_columns = torch.cat(
        [torch.arange(D), torch.arange(D + hidden, D + hidden + slot_actions), torch.arange(D, D + hidden)]
    )
    layout = {
        "obj_extractor.cnn1.weight": ("encoder.cnn.0.weight", (c,)),
        "obj_extractor.cnn1.bias": ("encoder.cnn.0.bias", (c,)),
        "obj_extractor.cnn2.weight": ("encoder.cnn.3.weight", (every, c)),
        "obj_extractor.cnn2.bias": ("encoder.cnn.3.bias", (every,)),
        "transition_model.node_mlp.0.weight": ("transition.dynamics.0.weight", (every, node_columns)),
    }
    for leaf in ("weight", "bias", "running_mean", "running_var"):
        layout[f"obj_extractor.ln1.{leaf}"] = (f"encoder.cnn.1.{leaf}", (c,))
    layout["obj_extractor.ln1.num_batches_tracked"] = ("encoder.cnn.1.num_batches_tracked", ())
    modules = {
        "obj_encoder.fc1": "encoder.mlp.0",
        "obj_encoder.fc2": "encoder.mlp.2",
        "obj_encoder.ln": "encoder.mlp.3",
        "obj_encoder.fc3": "encoder.mlp.5",
    }
    for i in (0, 2, 3, 5):
        modules[f"transition_model.edge_mlp.{i}"] = f"transition.edge.{i}"
        modules[f"transition_model.node_mlp.{i}"] = f"transition.dynamics.{i}"
    for ref, ours in modules.items():
        for leaf in ("weight", "bias"):
            layout.setdefault(f"{ref}.{leaf}", (f"{ours}.{leaf}", (every,)))
    return layout


class FloatFrames(nn.Module):
    """cwm_plsm's SlotEncoder on c-swm's float frames (it divides uint8 frames by 255 itself; these are already in
    [0, 1]), recording each pass's object maps, latents (with their gradients) and BatchNorm running stats."""

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder, self.passes = encoder, []

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        maps = self.encoder.cnn(frames)
        z = self.encoder.mlp(maps.flatten(2))
        z.retain_grad()
        bn = self.encoder.cnn[1]
        stats = {"running_mean": bn.running_mean.clone(), "running_var": bn.running_var.clone()}
        self.passes.append({"maps": maps, "z": z, **stats, "num_batches_tracked": bn.num_batches_tracked.clone()})
        return z


def run_cswm_fixture(step_losses=None) -> tuple[dict, dict]:
    """One training step of cwm_plsm.py's slot model at c-swm's parameters on the stored batch: (ours, reference)."""
    step_losses = step_losses or C.step_losses
    fx = load("cswm_step.pt")
    cfg, out, b = fx["config"], fx["outputs"], fx["batch"]
    K, D, A = cfg["num_objects"], cfg["embedding_dim"], cfg["num_actions"]
    args = C.resolve_defaults(
        C.Args(
            env="shapes",
            arch="slots",
            plsm=False,
            hidden_dim=cfg["hidden_dim"],
            num_slots=K,
            slot_dim=D,
            extractor=cfg["encoder"],
            copy_action=cfg["copy_action"],
        )
    )
    assert args.hinge == "state" and args.margin == cfg["hinge"], "C-SWM's defaults: c-swm's hinge against z_t, margin 1"
    encoder, transition = C.build_model(args, (3, 50, 50), A, torch.device("cpu"))
    encoder, transition = encoder.double(), transition.double()
    ours = {
        **{f"encoder.{n}": t for n, t in encoder.state_dict(keep_vars=True).items()},
        **{f"transition.{n}": t for n, t in transition.state_dict(keep_vars=True).items()},
    }
    layout = cswm_layout(K, D, cfg["hidden_dim"], A // K)
    reference = {**fx["reference_params"], **fx["reference_buffers"]}
    assert sorted(layout) == sorted(reference), "the mapping must cover every reference parameter and buffer"
    with torch.no_grad():
        for name, tensor in ours.items():  # what the reference does not fill: zero convolutions, BatchNorm 1 / 0
            if name.startswith("encoder.cnn.") and "num_batches" not in name:
                tensor.fill_(1.0 if name.endswith(("1.weight", "running_var")) else 0.0)
        for ref, (name, index) in layout.items():
            ours[name][index] = reference[ref]
    encoder.train(), transition.train()
    frames = FloatFrames(encoder)
    obs, next_obs = b["palette"][b["obs_index"].long()], b["palette"][b["next_obs_index"].long()]
    terms, z, _ = step_losses(frames, transition, obs, next_obs, b["action"], b["neg_perm"], args, 2.0 / K)
    loss = sum(terms.values())
    loss.backward()
    (first, second), c = frames.passes, slice(0, CSWM_CHANNELS)
    z_pred = transition(first["z"].detach(), b["action"])[0]
    pos = 2.0 / K * (z_pred - second["z"].detach()).pow(2).sum((1, 2))  # c-swm's energy: 0.5/sigma^2 * mean over slots
    neg = 2.0 / K * (first["z"].detach()[b["neg_perm"]] - first["z"].detach()).pow(2).sum((1, 2))
    pairs = {
        "objs": (first["maps"], out["objs"]),
        "next_objs": (second["maps"], out["next_objs"]),
        "z": (first["z"], out["z"]),
        "z_next": (second["z"], out["z_next"]),
        "z_pred": (z_pred, out["z_pred"]),
        "pred_trans": (z_pred - first["z"], out["pred_trans"]),
        "pos_energy": (pos, out["pos_energy"]),
        "neg_energy": (neg, out["neg_energy"]),
        "hinge_per_sample": ((1.0 - neg).clamp(min=0), out["hinge_per_sample"]),
        "pos_loss": (terms["contrastive_pos"], out["pos_loss"]),
        "neg_loss": (terms["contrastive_neg"], out["neg_loss"]),
        "loss": (loss, out["loss"]),
        "z_grad": (first["z"].grad, out["z_grad"]),
        "z_next_grad": (second["z"].grad, out["z_next_grad"]),
    }
    for label, recorded in (("bn_running_after_obs", first), ("bn_running_after_next_obs", second)):
        for stat, ref in out[label].items():
            pairs[f"{label}.{stat}"] = (recorded[stat][c] if recorded[stat].dim() else recorded[stat], ref)
    grads = {n: t.grad for n, t in ours.items() if isinstance(t, nn.Parameter)}
    for ref, g in fx["grads"].items():
        if ref != "obj_extractor.cnn1.bias":  # analytically zero (train-mode BN removes it): rounding noise, see below
            name, index = layout[ref]
            pairs[f"grad {ref}"] = (grads[name][index], g)
    name, index = layout["obj_extractor.cnn1.bias"]
    pairs["|grad obj_extractor.cnn1.bias| (absolute)"] = (grads[name][index].abs().max(), torch.tensor(0.0))
    padded = [grads["encoder.cnn.0.weight"][CSWM_CHANNELS:], grads["encoder.cnn.3.weight"][:, CSWM_CHANNELS:]]
    pairs["grad of the zero-padded channels"] = (torch.cat([g.flatten() for g in padded]).abs().max(), torch.tensor(0.0))
    return pairs, out


def test_cswm_step_matches_reference():
    """c-swm's train.py step: both extractor passes (BatchNorm in train mode, running stats updated twice), the slot
    latents, the transition's delta, the energies, the hinge, the loss, dL/dz, dL/dz' and every parameter gradient."""
    pairs, _ = run_cswm_fixture()
    absolute = {k: pairs.pop(k) for k in list(pairs) if "absolute" in k or "zero-padded" in k}
    compare(pairs, CSWM_TOL, "cswm_step.pt")
    compare(absolute, 1e-14, "cswm_step.pt, gradients that are analytically zero (absolute)")


def test_cswm_eval_ranking_matches_reference():
    """c-swm's eval.py at horizon 1 on its own model's float32 latents: the squared distances, Hits@1 and MRR exact."""
    ev = load("cswm_step.pt")["eval"]
    target, pred = ev["next_states"].flatten(1), ev["pred_states"].flatten(1)
    assert target.dtype == torch.float32
    dist = C.squared_distances(target[:, None], pred[None])  # row i = target i, column j = prediction j
    compare({"dist_matrix": (dist, ev["dist_matrix"])}, 1e-6, "cswm_step.pt eval, squared distances (float32)")
    ranks = (dist < dist.diagonal()[:, None]).sum(1)  # the stored ranks: ties go in the sample's favour
    assert torch.equal(ranks, ev["ranks"])
    for chunk in (7, 100):  # the chunked eval ranks as c-swm's one batch does
        metrics = C.ranking_metrics(target, pred, chunk=chunk)
        assert metrics == {"hits_at_1": ev["hits_at_1"], "mrr": ev["mrr"]}, metrics


# ---------------------------------------------------------------------------------------------------------------------
# SPR's replay sampling (mila-iqia/spr @ 0b9dd4e on rlpyt b32d589d): n-step returns, done_n, bootstrap frames, actions
# and dones at chosen indices of a synthetic 300-step stream with life losses and game overs at every n-step offset
# ---------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def replay_fx():
    return torch.load(DATA / "spr_replay_sample.pt", weights_only=False)


def stream_buffer(fx: dict, capacity: int) -> S.ReplayBuffer:
    """The stream through ReplayBuffer.add as the training loop adds it: each (2, 4) frame tiled to 84 x 84, its
    position in the life, the raw reward (the buffer stores whatever it is given) and d_t."""
    s, buf = fx["stream"], S.ReplayBuffer(capacity, fx["config"]["pri_alpha"])
    for t in range(fx["config"]["stream_length"]):
        frame = np.tile(s["frames"][t, 0].numpy(), (42, 21))
        buf.add(frame, int(s["life_pos"][t]), int(s["actions"][t]), float(s["rewards"][t]), float(s["dones"][t]))
    return buf


def replay_batch(fx: dict, part: str, n_step_done: str = "reference") -> tuple[dict, dict, dict]:
    cfg, p = fx["config"], fx[part]
    capacity = min(p["buffer_T"], 100_000)  # spr_plsm.py's ring holds min(--buffer-size, --total-timesteps) steps
    buf = stream_buffer(fx, capacity)
    assert buf.cursor == p["cursor_after_stream"] % capacity
    idx = p["T_idxs"].numpy()
    got = buf.batch(idx, cfg["n_step_return"], cfg["jumps"], cfg["discount"], n_step_done)
    return buf, got, p["outputs"]


def frames_of(stacks: np.ndarray) -> np.ndarray:
    """Undo the tiling: (..., 84, 84) -> the (..., 1, 2, 4) frames the reference stored."""
    return stacks[..., None, :2, :4]


@pytest.mark.parametrize("part", ["main", "wrap"])
def test_spr_replay_sampleable_set_matches_reference(replay_fx, part):
    """rlpyt's sum tree never samples the 3 oldest slots nor the 1 + n + (K + 1) = 17 newest steps."""
    cfg, p = replay_fx["config"], replay_fx[part]
    buf = stream_buffer(replay_fx, min(p["buffer_T"], 100_000))
    got = np.flatnonzero(buf.valid_mask(cfg["n_step_return"], cfg["jumps"]))
    np.testing.assert_array_equal(got, np.sort(p["sampleable_slots"].numpy()))


@pytest.mark.parametrize("part", ["main", "wrap"])
def test_spr_replay_batch_matches_reference(replay_fx, part):
    """Returns to 1e-6, done_n, the bootstrap frames, the observation rows up to the first done, a_t..a_{t+K} and
    d_t..d_{t+K} exactly; in the wrapped ring, the two reference behaviours this repo does not copy (its docs)."""
    _, got, ref = replay_batch(replay_fx, part)
    s, t = replay_fx["stream"], replay_fx[part]["stream_t"].numpy()
    K = replay_fx["config"]["jumps"]
    np.testing.assert_allclose(got["returns"], ref["return_n"].double().numpy(), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(frames_of(got["next_obs"]), ref["bootstrap_obs"].numpy())
    np.testing.assert_array_equal(got["dones"], ref["done_seq"].numpy())
    first = np.where(ref["done_seq"].any(1), ref["done_seq"].int().argmax(1), K)  # rows after it: stored, not copied
    obs, ref_obs = frames_of(got["obs"]), ref["obs"][:, : K + 1].numpy()
    for i, j in enumerate(first):
        np.testing.assert_array_equal(obs[i, : j + 1], ref_obs[i, : j + 1], err_msg=f"stream t={t[i]}")
    textbook_actions = s["actions"].numpy()[t[:, None] + np.arange(K + 1)]
    np.testing.assert_array_equal(got["actions"], textbook_actions)
    ref_actions, ref_done_n = ref["all_action"][:, 1 : K + 2].numpy(), ref["done_n"].numpy()
    if part == "main":
        np.testing.assert_array_equal(got["actions"], ref_actions)
        np.testing.assert_array_equal(got["done_n"], ref_done_n)
        return
    # the reference's last n - 1 ring slots store any(d_t..d_{t+9}) (compute_returns' copy branch); this repo d_t
    assert t[ref_done_n != ref["done_seq"][:, 0].numpy()].tolist() == [247, 248, 249, 250, 251, 252, 254, 255]
    np.testing.assert_array_equal(got["done_n"], ref["done_seq"][:, 0].numpy())  # d_t everywhere, as in SPR's own ring
    # extract_sequences puts the one wrapped row last at ring slot 0 (t = 256): the reference's a_t.. are a_257..
    shifted = np.flatnonzero((got["actions"] != ref_actions).any(1))
    assert t[shifted].tolist() == [256]
    np.testing.assert_array_equal(ref_actions[shifted[0]], s["actions"].numpy()[257:263])


def test_spr_replay_n_step_done_any_is_the_textbook_done(replay_fx):
    """--n-step-done any: done_n = any(d_t..d_{t+9}), the same returns."""
    _, got, ref = replay_batch(replay_fx, "main", "any")
    np.testing.assert_array_equal(got["done_n"], ref["textbook_done_n"].numpy())
    np.testing.assert_allclose(got["returns"], ref["return_n"].double().numpy(), rtol=0, atol=1e-6)


def test_spr_replay_draws_only_sampleable_indices_and_keeps_the_first_duplicate_priority(replay_fx):
    cfg, p = replay_fx["config"], replay_fx["main"]
    buf = stream_buffer(replay_fx, 100_000)
    np.random.seed(0)
    draw = lambda: buf.sample(128, 0.4, cfg["n_step_return"], cfg["jumps"], cfg["discount"])["idx"]
    drawn = np.concatenate([draw() for _ in range(10)])
    assert set(drawn) <= set(p["sampleable_slots"].tolist()) and {3, 282} <= set(drawn)
    idx = np.array([40, 7, 40, 282, 7])
    buf.update_priorities(idx, np.array([4.0, 9.0, 16.0, 25.0, 36.0]))
    assert buf.priorities[[40, 7, 282]].tolist() == [2.0, 3.0, 5.0]  # p^alpha of each index's first priority
