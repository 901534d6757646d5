import numpy as np
import pytest
import torch
from conftest import ROOT

import spr_plsm as S

DATA = ROOT / "tests" / "data"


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
    drawn = np.concatenate([buf.sample(256, 0.4, cfg["n_step_return"], cfg["jumps"], cfg["discount"])["idx"]
                            for _ in range(20)])  # fmt: skip
    assert set(drawn) <= set(p["sampleable_slots"].tolist()) and {3, 282} <= set(drawn)
    idx = np.array([40, 7, 40, 282, 7])
    buf.update_priorities(idx, np.array([4.0, 9.0, 16.0, 25.0, 36.0]))
    assert buf.priorities[[40, 7, 282]].tolist() == [2.0, 3.0, 5.0]  # p^alpha of each index's first priority
