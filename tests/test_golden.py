"""Reference-fixture tests: this repo's modules, loaded with the reference implementations' own parameters and fed
their stored batches and noise draws, must reproduce the numbers the reference code computed.

The fixtures in tests/data/ were computed by the reference code itself (nicklashansen/tdmpc, mila-iqia/spr with
rlpyt at SPR's pin, zchuning/repo, tkipf/c-swm), patched only to run on a CPU; tests/data/README.md gives their
provenance, keys and tolerances. Each test maps the reference parameter names onto this repo's layers (the mapping is
written once, in the test), runs this repo's own loss and update code, and compares every stored output.
"""

import torch
from conftest import ROOT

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


# ---------------------------------------------------------------------------------------------------------------------
# TD-MPC v1 (nicklashansen/tdmpc @ f4d85ec), one TDMPC.update, float64: the baseline and PLSM built on the reference
# ---------------------------------------------------------------------------------------------------------------------
import copy  # noqa: E402

import pytest  # noqa: E402

import tdmpc_plsm as T  # noqa: E402

TDMPC_FIXTURES = {False: "tdmpc_v1_update.pt", True: "tdmpc_v1_plsm_update.pt"}
TDMPC_TOL = 1e-12  # tests/data/README.md: float64, another layout reaches the same values up to rounding


def told_layout(plsm: bool, M: int) -> dict:
    """reference name -> (this repo's parameter name, a view of that parameter in the reference's (out, in) layout).

    tdmpc_plsm.TOLD packs the dynamics (PLSM: the query) and the reward side by side in `_next`, and Q1 / Q2 in `_Q`:
    first layers in one (in, G*M) matrix, group g's columns g*M:(g+1)*M; the middle layers stacked [g]; the last ones
    per group. The encoder, the policy and PLSM's `_dynamics` d(h, a) are nn.Sequential MLPs, one to one.
    """
    layout = {}
    plain = ["_encoder.0", "_encoder.2", "_pi.0", "_pi.2", "_pi.4"]
    if plsm:  # PLSM: d(h, a)
        plain += ["_dynamics.0", "_dynamics.2", "_dynamics.4"]
    for name in plain:
        layout[f"{name}.weight"] = (f"{name}.weight", lambda t: t)
        layout[f"{name}.bias"] = (f"{name}.bias", lambda t: t)
    heads = [("_query" if plsm else "_dynamics", "_next", 0), ("_reward", "_next", 1), ("_Q1", "_Q", 0), ("_Q2", "_Q", 1)]
    for ref, ours, g in heads:
        first, middle, last = ("0", "3", "5") if ours == "_Q" else ("0", "2", "4")
        cols = slice(g * M, (g + 1) * M)
        layout[f"{ref}.{first}.weight"] = (f"{ours}.w1", lambda t, c=cols: t[:, c].T)
        layout[f"{ref}.{first}.bias"] = (f"{ours}.b1", lambda t, c=cols: t[c])
        if ours == "_Q":  # the LayerNorm's affine
            layout[f"{ref}.1.weight"] = (f"{ours}.ln_weight", lambda t, g=g: t[g])
            layout[f"{ref}.1.bias"] = (f"{ours}.ln_bias", lambda t, g=g: t[g])
        layout[f"{ref}.{middle}.weight"] = (f"{ours}.w2", lambda t, g=g: t[g].T)
        layout[f"{ref}.{middle}.bias"] = (f"{ours}.b2", lambda t, g=g: t[g])
        layout[f"{ref}.{last}.weight"] = (f"{ours}.w3.{g}", lambda t: t.T)
        layout[f"{ref}.{last}.bias"] = (f"{ours}.b3.{g}", lambda t: t)
    return layout


def in_reference_layout(tensors: dict, layout: dict) -> dict:
    """this repo's {name: tensor} (parameters or their gradients), read out under the reference's names"""
    return {ref: view(tensors[ours]) for ref, (ours, view) in layout.items() if tensors[ours] is not None}


def load_told(model: T.TOLD, state: dict, layout: dict) -> None:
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
    args = T.resolve_defaults(T.Args(
        plsm=plsm, beta=cfg["beta"] if plsm else None, latent_dim=cfg["latent_dim"], mlp_dim=cfg["mlp_dim"],
        enc_dim=cfg["enc_dim"], horizon=cfg["horizon"], batch_size=cfg["batch_size"], learning_rate=cfg["lr"],
        rho=cfg["rho"], consistency_coef=cfg["consistency_coef"], reward_coef=cfg["reward_coef"],
        value_coef=cfg["value_coef"], discount=cfg["discount"], min_std=cfg["min_std"],
        grad_clip_norm=cfg["grad_clip_norm"], tau=cfg["tau"], update_freq=cfg["update_freq"]))  # fmt: skip
    layout = told_layout(plsm, cfg["mlp_dim"])
    model = T.TOLD(cfg["obs_shape"][0], cfg["action_dim"], args).double()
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
