"""RePo reference fixtures (tests/data/README.md, section 3): repo_plsm.py's own modules, loaded with zchuning/repo's
parameters and fed its stored batch and Gaussian draws, run one training iteration (model, dual, actor, value) and
must reproduce every number the reference computed, at 1e-12 relative in float64.

The training iteration is not copied here: the body of the script's own training loop (the `for _ in
range(args.train_steps)` block under `if __name__ == "__main__":`) is taken from the script's source and run once,
so the order of operations under test is the script's (model Adam step, dual step, imagination with the updated
model, actor step, value step). Only its inputs are replaced: the replay buffer hands out the fixture's batch,
`preprocess` is the fixture's float32 look-up table, and `torch.randn_like` / `torch.randn` return the stored draws.
"""

import ast
import inspect
import math
from pathlib import Path

import pytest
import torch
import torch.nn as nn
from test_golden import compare, load

import repo_plsm

FIXTURES = ["repo_update.pt", "repo_plsm_update.pt"]
TOL = 1e-12  # the README's tolerance for both RePo fixtures (this check measured 0 to 5e-16)

# reference module -> (project module, its path inside it); parameter names (weight, bias, weight_ih, ...) are shared
MAPPING = {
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
DEFAULTS = {"gamma": "gamma", "gae_lambda": "gae_lambda", "action_ent_coef": "action_entropy", "target_kl": "target_kl",
            "kl_alpha": "kl_balance", "init_beta": "init_lagrange", "beta_lr": "lagrange_lr", "model_lr": "model_lr",
            "actor_lr": "actor_lr", "value_lr": "value_lr", "grad_clip_norm": "grad_clip"}  # fmt: skip


def project_name(ref_name: str) -> tuple[str, str]:
    module, param = ref_name.rsplit(".", 1)
    owner, path = MAPPING[module]
    return owner, f"{path}.{param}"


def reference_params(fx: dict) -> dict:
    """Every reference parameter in float64; the encoder is stored as int8 * 2^e (exact in float32 and float64)."""
    encoder = {f"encoder.{n}": q.double() * 2.0 ** fx["encoder_exp2"][n] for n, q in fx["encoder_int8"].items()}
    return {**fx["reference_params"], **encoder}


def fixture_args(cfg: dict) -> repo_plsm.Args:
    """The README's mapping: the fixture's sizes; every other training setting at the project's defaults."""
    plsm = {"beta": cfg["beta"], "query_dim": cfg["query_dim"]} if cfg["plsm"] else {}
    args = repo_plsm.Args(plsm=cfg["plsm"], batch_size=cfg["batch_size"], chunk_length=cfg["chunk_size"],
                          deter_size=cfg["belief_size"], stoch_size=cfg["state_size"], hidden_size=cfg["hidden_size"],
                          horizon=cfg["horizon"], **plsm)  # fmt: skip
    assert cfg["embedding_size"] == 1024 and cfg["latent_ent_coef"] == 0 and cfg["min_std"] == 0.1
    assert cfg["kl_alpha"] == cfg["prior_train_steps"] / (cfg["prior_train_steps"] + 1)
    return args


def training_loop_body():
    """The script's training-loop body, compiled from its source with the script's file name and line numbers, to run
    once: the `for _ in range(args.train_steps)` loop with range(1)."""
    source = Path(inspect.getsourcefile(repo_plsm)).read_text()
    loops = [node for node in ast.walk(ast.parse(source)) if isinstance(node, ast.For)
             and ast.unparse(node.iter) == "range(args.train_steps)"]  # fmt: skip
    assert len(loops) == 1, "repo_plsm.py no longer has exactly one `for _ in range(args.train_steps)` training loop"
    loop = loops[0]
    loop.iter = ast.copy_location(ast.parse("range(1)", mode="eval").body, loop.iter)
    return compile(ast.fix_missing_locations(ast.Module(body=[loop], type_ignores=[])), repo_plsm.__file__, "exec")


class FixtureBuffer:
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
        self.draws = [(f"{key}[{step}]", noise[key] if noise[key].dim() == len(shape) else noise[key][step])
                      for key, step, _, shape in fx["noise_draw_order"] if key != "observe_prior_unused"]  # fmt: skip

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


def run_update(fx: dict, mutate=None) -> dict:
    """One training iteration of the script on the fixture. Returns what it computed, recorded from outside: the loop
    body's locals, the observe / imagination / head outputs (wrappers and forward hooks), the pre-clip norms and the
    gradients. `mutate(namespace, monkeypatch)` may break something first (the mutation check)."""
    args = fixture_args(fx["config"])
    action_dim = fx["config"]["action_dim"]
    modules = {"wm": repo_plsm.WorldModel(args, action_dim),
               "actor": repo_plsm.Actor(args.deter_size + args.stoch_size, args.hidden_size, action_dim),
               "value": repo_plsm.mlp(args.deter_size + args.stoch_size, args.hidden_size, 3, 1)}  # fmt: skip
    states = {owner: {} for owner in modules}
    for ref_name, p in reference_params(fx).items():
        owner, name = project_name(ref_name)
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
        hooks = [m.register_forward_hook(lambda _, __, out, k=k: heads[k].append(out))
                 for k, m in (("prior", wm.rssm.fc_prior), ("reward", wm.reward), ("value", value))]  # fmt: skip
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

    namespace = {**vars(repo_plsm), "args": args, "device": torch.device("cpu"), "buffer": FixtureBuffer(fx["batch"]),
                 "writer": None, "global_step": 0, "skipped": 0, "sums": {}, "count": 0, **modules}  # fmt: skip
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
            exec(training_loop_body(), namespace)
    finally:
        torch.set_default_dtype(dtype)
    assert not noise.draws, f"the script drew fewer Gaussian tensors than the reference; left: {[n for n, _ in noise.draws]}"
    assert namespace["count"] == 1, "the training step was skipped"
    rec.update({k: namespace[k] for k in ("terms", "stats", "model_loss", "lagrange_loss", "behaviour", "log_lagrange")})
    # each group's backward is the last to write its parameters' .grad, and the Adam steps leave .grad as it was
    rec["grads"] = {ref_name: modules[owner].get_parameter(name).grad
                    for ref_name, (owner, name) in ((r, project_name(r)) for r in reference_params(fx))}  # fmt: skip
    rec["args"], rec["modules"] = args, modules
    return rec


def pairs_by_group(fx: dict, rec: dict) -> dict:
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
    groups["observe"] = {"beliefs": post["belief"], "posterior_states": post["state"], "posterior_means": post["post_mean"],
                         "posterior_std_devs": post["post_std"], "prior_means": post["prior_mean"],
                         "prior_std_devs": post["prior_std"], "embeds": embeds[..., :64],
                         "embed_grad": rec["embeds"].grad.view(T - 1, B, -1)}  # fmt: skip
    if args.plsm:  # PLSM:
        groups["observe"]["h"] = post["h"]

    model_norm, actor_norm, value_norm = rec["norms"]
    norms = {"model": model_norm, "actor": actor_norm, "value": value_norm}
    owners = {"wm": "model", "actor": "actor", "value": "value"}
    for g in norms:
        groups[f"{g}_grads"] = {f"{g}_grad_norm": norms[g]}
    for name in fx["grads"]:
        groups[f"{owners[project_name(name)[0]]}_grads"][name] = rec["grads"][name]
    for name, sample in fx["encoder_grad_samples"].items():
        groups["model_grads"][f"{name}[sampled]"] = rec["grads"][name].flatten()[sample["flat_index"].long()]
    for name in fx["grad_norms_per_param"]:
        groups[f"{owners[project_name(name)[0]]}_grads"][f"|{name}|"] = rec["grads"][name].norm()

    imag_belief, imag_state = rec["imag"]
    heads = rec["heads"]
    prior_mean, prior_std = repo_plsm.RSSM.gaussian(torch.stack(heads["prior"]))
    groups["imagination"] = {"imag_beliefs": imag_belief, "imag_states": imag_state, "imag_prior_means": prior_mean,
                             "imag_prior_std_devs": prior_std, "imag_reward_preds": heads["reward"][0].squeeze(-1),
                             "imag_value_preds": heads["value"][0].squeeze(-1), "lambda_returns": rec["returns"],
                             "action_entropy": rec["behaviour"]["action_entropy"]}  # fmt: skip
    groups["actor_grads"]["actor_loss"] = rec["behaviour"]["actor_loss"]
    groups["value_grads"]["value_loss"] = rec["behaviour"]["value_loss"]

    refs = {**out, **fx["grads"], **{f"|{n}|": v for n, v in fx["grad_norms_per_param"].items()},
            **{f"{n}[sampled]": s["value"] for n, s in fx["encoder_grad_samples"].items()}}  # fmt: skip
    return {g: {name: (got, torch.as_tensor(refs[name])) for name, got in pairs.items()} for g, pairs in groups.items()}


GROUPS = ["losses", "observe", "model_grads", "imagination", "actor_grads", "value_grads"]


@pytest.fixture(scope="module", params=FIXTURES)
def repo_update(request):
    fx = load(request.param)
    rec = run_update(fx)
    return request.param, fx, rec, pairs_by_group(fx, rec)


def test_repo_fixture_setup(repo_update):
    """The fixture's settings are the project's defaults, its clip group is the project's model group, the script's
    own preprocess gives the reference's float32 look-up table, and every stored output is checked below."""
    name, fx, rec, groups = repo_update
    for key, field in DEFAULTS.items():
        assert getattr(rec["args"], field) == fx["config"][key], f"{name}: --{field} {getattr(rec['args'], field)} != {key}"
    wm_names = {ref for ref in reference_params(fx) if project_name(ref)[0] == "wm"}
    assert wm_names == set(fx["model_param_order"]), "the model optimiser and clip group differ from the reference's"
    assert len(list(rec["modules"]["wm"].parameters())) == len(wm_names)  # no probe decoder in the clip group
    levels = torch.arange(256).to(torch.uint8)
    assert torch.equal(repo_plsm.preprocess(levels).double(), fx["batch"]["obs_lut"])
    checked = {n for pairs in groups.values() for n in pairs}
    unused = {"probe_obs_loss_unused", "latent_entropy_unused", "reference_log"}  # no part of this repo's update
    assert set(fx["outputs"]) - unused <= checked, f"{name}: outputs not compared: {set(fx['outputs']) - unused - checked}"


@pytest.mark.parametrize("group", GROUPS)
def test_repo_matches_reference(repo_update, group):
    """Each group of the reference's numbers, at the README's 1e-12 relative (float64)."""
    name, _, _, groups = repo_update
    compare(groups[group], TOL, f"{name} {group}")
