import numpy as np
import pytest

import datasets as D


def test_push_rules():
    # Two objects on a 5x5 grid: object 0 at the top-left corner, object 1 just right of it.
    pos = np.array([[[0, 0], [0, 1]]] * 5)
    present = np.ones((5, 2), dtype=bool)
    # up (off the grid), left (off the grid), right (into object 1), down (free), object 1 right (free)
    actions = np.array([0 * 4 + 0, 0 * 4 + 3, 0 * 4 + 1, 0 * 4 + 2, 1 * 4 + 1])
    new = D.push(pos, present, actions)
    np.testing.assert_array_equal(new[0], pos[0])  # off the grid: no-op
    np.testing.assert_array_equal(new[1], pos[1])
    np.testing.assert_array_equal(new[2], pos[2])  # into an occupied cell: no-op, no pushing chain
    np.testing.assert_array_equal(new[3], [[1, 0], [0, 1]])
    np.testing.assert_array_equal(new[4], [[0, 0], [0, 2]])
    # an absent object does not block
    absent = np.array([[True, False]])
    np.testing.assert_array_equal(D.push(pos[:1], absent, np.array([1]))[0], [[0, 1], [0, 1]])


def test_block_pushing_trajectories_follow_the_rules():
    positions, present, actions = D.block_pushing(50, 30, 9, 9, seed=0)
    assert actions.min() >= 0 and actions.max() < 36
    for t in range(30):
        np.testing.assert_array_equal(positions[:, t + 1], D.push(positions[:, t], present, actions[:, t]))
        moved = np.any(positions[:, t + 1] != positions[:, t], axis=2)  # (E, K)
        assert moved.sum(axis=1).max() <= 1
        rows = np.nonzero(moved.any(axis=1))[0]
        assert np.all(moved[rows, actions[rows, t] // 4])  # only the acted-on object ever moves
    assert (positions[:, 1:] != positions[:, :-1]).any()  # and some moves do happen
    cells = positions[..., 0] * 5 + positions[..., 1]
    assert all(len(set(c)) == 9 for c in cells.reshape(-1, 9))  # objects never overlap


@pytest.mark.parametrize("kind", ["shapes", "cubes"])
def test_grid_world_frames_show_the_objects(kind, data_dir):
    ep = getattr(D, kind)(num_episodes=4, episode_length=5, data_dir=data_dir)
    assert ep.frames.shape == (4, 6, 3, 50, 50) and ep.frames.dtype == np.uint8
    assert ep.actions.shape == (4, 5) and ep.num_actions == 36 and ep.stack == 1 and ep.obs_shape == (3, 50, 50)
    positions, _, actions = D.block_pushing(4, 5, 9, 9, seed=1)
    np.testing.assert_array_equal(actions, ep.actions)
    if kind == "shapes":  # each object's cell centre holds its Set1 colour
        colors = np.round(D._hex_rgb(D.SET1) * 255).astype(np.uint8)
        for k in range(9):
            r, c = positions[0, 0, k] * 10 + 5
            np.testing.assert_array_equal(ep.frames[0, 0, :, r, c], colors[k])
    # frames change exactly when an object moves
    moved = np.any(positions[:, 1:] != positions[:, :-1], axis=(2, 3))
    changed = np.any(ep.frames[:, 1:] != ep.frames[:, :-1], axis=(2, 3, 4))
    np.testing.assert_array_equal(moved, changed)


def test_cubes_have_nine_distinct_colours():
    assert len(set(D.CUBE_COLORS)) == 9 and D.CUBE_COLORS[:5] == ["#800080", "#008000", "#ffa500", "#0000ff", "#a52a2a"]


def test_fewer_objects_variant(data_dir):
    ep = D.shapes(num_episodes=20, episode_length=10, present_objects=3, seed=5, data_dir=data_dir)
    assert ep.num_actions == 36  # the training action space is kept
    positions, present, actions = D.block_pushing(20, 10, 9, 3, seed=5)
    assert (present.sum(1) == 3).all()
    assert present[np.arange(20)[:, None], actions // 4].all()  # actions only for present objects
    background = (ep.frames[:, 0].reshape(20, 3, 5, 10, 5, 10).max(axis=(1, 3, 5)) > 0).sum(axis=(1, 2))
    np.testing.assert_array_equal(background, 3)  # three occupied cells per image


def test_datasets_are_deterministic_and_cached(tmp_path):
    a = D.shapes(num_episodes=5, episode_length=4, seed=3, data_dir=tmp_path / "a")
    b = D.shapes(num_episodes=5, episode_length=4, seed=3, data_dir=tmp_path / "b")
    c = D.shapes(num_episodes=5, episode_length=4, seed=4, data_dir=tmp_path / "a")
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert len(files) == 2 and all(f.startswith("shapes-") and f.endswith(".npz") for f in files)  # keyed by seed

    def fail():
        raise AssertionError("the cache was not reused")

    params = dict(num_episodes=5, episode_length=4, num_objects=9, present_objects=9, seed=3)
    again = D.cached("shapes", params, fail, tmp_path / "a")
    np.testing.assert_array_equal(again.frames, a.frames)
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "a").iterdir())


def test_corrupt_cache_is_rebuilt(tmp_path, capsys):
    a = D.shapes(num_episodes=3, episode_length=2, data_dir=tmp_path)
    (cache,) = tmp_path.iterdir()
    cache.write_bytes(cache.read_bytes()[:100])  # truncated, as by a full disk
    b = D.shapes(num_episodes=3, episode_length=2, data_dir=tmp_path)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert "unreadable" in capsys.readouterr().err
    np.testing.assert_array_equal(D.shapes(num_episodes=3, episode_length=2, data_dir=tmp_path).frames, a.frames)


def test_cache_write_is_atomic(tmp_path, monkeypatch):
    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # a run killed while writing

    monkeypatch.setattr(np, "savez", killed)
    with pytest.raises(KeyboardInterrupt):
        D.shapes(num_episodes=2, episode_length=2, data_dir=tmp_path)
    assert not any(p.suffix == ".npz" for p in tmp_path.iterdir())  # no broken cache to be loaded later


@pytest.mark.parametrize("game,frameskip", [("pong", 4), ("spaceinvaders", 3)])
def test_atari_dataset_shape(game, frameskip, data_dir):
    ep = D.atari(game, num_episodes=3, episode_length=10, data_dir=data_dir)
    assert D.ATARI[game][1] == frameskip
    assert ep.frames.shape == (3, 12, 3, 50, 50) and ep.frames.dtype == np.uint8
    assert ep.actions.shape == (3, 10) and ep.num_actions == 6 and ep.stack == 2
    assert ep.obs_shape == (6, 50, 50) and ep.actions.min() >= 0 and ep.actions.max() < 6
    obs = ep.observations(4)  # c-swm's concat(f_t, f_{t-1}): newest frame first
    np.testing.assert_array_equal(obs[:, :3], ep.frames[:, 5])
    np.testing.assert_array_equal(obs[:, 3:], ep.frames[:, 4])
    assert ep.frames.std() > 0 and not np.array_equal(ep.frames[0], ep.frames[1])


def test_dsprites_actions_and_factors(data_dir):
    ep = D.dsprites(num_episodes=30, episode_length=20, data_dir=data_dir)
    assert ep.frames.shape == (30, 21, 3, 64, 64) and ep.num_actions == 32 and ep.factors.shape == (30, 21, 4, 4)
    levels = np.array([32, 32, 6, 40])
    assert (ep.factors >= 0).all() and (ep.factors < levels).all()
    diff = ep.factors[:, 1:] - ep.factors[:, :-1]  # (E, T, sprite, factor)
    for e in range(30):
        for t in range(20):
            sprite, factor, sign = D.dsprites_action(int(ep.actions[e, t]))
            f = D.DSPRITES_FACTORS.index(factor)
            expected = np.zeros((4, 4))
            new = ep.factors[e, t, sprite, f] + sign * D.DSPRITES_STEPS[factor]
            if 0 <= new < levels[f]:
                expected[sprite, f] = sign * D.DSPRITES_STEPS[factor]
            np.testing.assert_array_equal(diff[e, t], expected)
    lit = (ep.frames.max(axis=2) > 0).mean()
    assert 0.02 < lit < 0.6  # sprites on a black background


def test_pixel_noise():
    frames = np.full((2, 3, 3, 32, 32), 128, dtype=np.uint8)
    a, b = D.add_pixel_noise(frames, 0.1, seed=0), D.add_pixel_noise(frames, 0.1, seed=0)
    np.testing.assert_array_equal(a, b)
    assert abs(a.astype(float).std() / 255 - 0.1) < 0.01
    assert D.add_pixel_noise(np.zeros_like(frames), 0.2, seed=0).min() == 0  # clipped to valid pixels


def test_bouncing_is_action_free(data_dir):
    ep = D.bouncing(num_episodes=6, episode_length=8, data_dir=data_dir)
    assert ep.num_actions == 0 and ep.stack == 4 and ep.frames.shape == (6, 12, 3, 64, 64) and ep.obs_shape == (12, 64, 64)
    assert (ep.frames[:, 1:] != ep.frames[:, :-1]).any()  # the balls move


def test_movi_loader(tmp_path):
    from PIL import Image

    with pytest.raises(FileNotFoundError, match="exported MOVi-E frames"):
        D.movi(tmp_path / "missing", "train")
    for v in range(2):
        (tmp_path / "movi" / "train" / f"video{v}").mkdir(parents=True)
        for i in range(7):
            Image.fromarray(np.full((32, 32, 3), 10 * i + v, dtype=np.uint8)).save(
                tmp_path / "movi/train" / f"video{v}/{i:03d}.png"
            )
    ep = D.movi(tmp_path / "movi", "train", episode_length=3, size=16, data_dir=tmp_path / "cache")
    assert ep.frames.shape == (2, 7, 3, 16, 16) and ep.num_actions == 0 and ep.stack == 4
    np.testing.assert_array_equal(ep.frames[1, :, 0, 0, 0], [10 * i + 1 for i in range(7)])  # frames in name order
