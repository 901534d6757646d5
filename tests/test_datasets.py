import errno
import os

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


def test_shape_masks_are_cswm_polygons():
    circle, triangle, square = D.shape_masks()
    # skimage.draw.polygon keeps the boundary: the square through a cell's corners covers 11 x 11 pixels
    assert square.shape == (11, 11) and square.all()
    # the triangle: apex at column 5 of the top row, an 11-px base on row 10, each row centred on column 5
    np.testing.assert_array_equal(triangle.sum(axis=1), [1, 1, 3, 3, 5, 5, 7, 7, 9, 9, 11])
    for row in triangle:
        cols = np.nonzero(row)[0]
        assert cols.min() + cols.max() == 10 and len(cols) == cols.max() - cols.min() + 1
    # the circle of radius 5 (strictly inside) stays in its 10 x 10 cell
    assert circle.sum() == 69 and not circle[10].any() and not circle[:, 10].any()
    assert circle[5, 1] and circle[5, 9] and not circle[5, 0]
    # the polygon rule itself, on a shape the sprites do not use: a diamond through integer points
    diamond = D.polygon_mask([0, 2, 4, 2], [2, 0, 2, 4], 5)
    np.testing.assert_array_equal(diamond.sum(axis=1), [1, 3, 5, 3, 1])


def test_shapes_bleed_and_paint_in_index_order():
    grid = np.full((2, 25), -1)
    grid[0, 0], grid[0, 5] = 2, 4  # a square (object 2) at (0, 0); a triangle (object 4) below it at (1, 0)
    grid[1, 24] = 2  # the square in the bottom-right corner
    frames = D.render_shapes(grid, 9).transpose(0, 2, 3, 1)
    colors = np.round(D._hex_rgb(D.SET1) * 255).astype(np.uint8)
    green, orange = colors[2], colors[4]
    lit = frames.max(axis=-1) > 0
    # the square covers rows and columns 0..10, one past its cell; the triangle, painted later, wins at its apex
    np.testing.assert_array_equal(frames[0, 10, 5], orange)
    assert (frames[0, :10, :11] == green).all() and (frames[0, 10, np.r_[0:5, 6:11]] == green).all()
    np.testing.assert_array_equal(lit[0].sum(axis=1)[11:21], [1, 3, 3, 5, 5, 7, 7, 9, 9, 11])  # the triangle's rows
    # in the corner the bleed is clipped by the image border: 10 x 10 pixels
    assert lit[1].sum() == 100 and lit[1, 40:, 40:].all()


def test_cubes_are_cswm_matplotlib_view():
    background, weight, alpha, order = layers = D.cube_layers()
    centre = [np.argwhere(alpha[r * 5 + c] > 0.5).mean(axis=0) for r, c in [(0, 0), (0, 4), (4, 0), (4, 4)]]
    # c-swm maps row to x and column to y in matplotlib's default view: (0, 0) is on the left, (0, 4) at the top,
    # (4, 0) at the bottom and (4, 4) on the right
    assert centre[0][1] < min(c[1] for c in centre[1:]) and centre[3][1] > max(c[1] for c in centre[:3])
    assert centre[1][0] < min(c[0] for c in centre[::2]) and centre[2][0] > max(c[0] for c in centre[1::2])
    # the 490 x 240 crop squashed to 50 x 50 makes each block a column about twice as tall as wide
    rows, cols = np.nonzero(alpha[12] > 0.5)
    assert np.ptp(rows) > 1.7 * np.ptp(cols)
    assert order[0] == 4 and order[-1] == 20  # the far corner is painted first, the near one last
    np.testing.assert_allclose(background[25, 25], 128 / 255, atol=1 / 255)  # the grey floor pane
    # the composite matches matplotlib's own full render of a crowded scene
    cells = [(0, 0), (0, 1), (1, 1), (2, 0), (2, 1), (2, 2), (4, 0), (4, 1), (4, 2)]
    grid = np.full((1, 25), -1)
    for k, (r, c) in enumerate(cells):
        grid[0, r * 5 + c] = k
    ours = D.render_cubes(grid, layers)[0].transpose(1, 2, 0).astype(int)
    from PIL import Image

    scene, _ = D._cube_scene(cells, D.CUBE_COLORS)
    reference = np.asarray(Image.fromarray(scene[..., :3]).resize((50, 50), Image.Resampling.LANCZOS)).astype(int)
    diff = np.abs(ours - reference)
    assert diff.mean() < 2.0 and (diff.max(axis=-1) > 20).mean() < 0.03
    assert np.abs(ours - np.roll(reference, 1, axis=1)).mean() > 4 * diff.mean()  # a one-pixel shift is far worse


def test_renderer_change_changes_the_cache_key(tmp_path, monkeypatch):
    # a cache written under the old key (no renderer field) holds other pixels: it must not be loaded
    old = dict(num_episodes=2, episode_length=2, num_objects=9, present_objects=9, seed=1)
    fake = D.Episodes(np.full((2, 3, 3, 50, 50), 7, np.uint8), np.zeros((2, 2), np.int64), 36, 1)
    D.cached("shapes", old, lambda: fake, tmp_path)
    fresh = D.shapes(num_episodes=2, episode_length=2, data_dir=tmp_path)
    assert not (fresh.frames == 7).all() and len(list(tmp_path.iterdir())) == 2
    # a new renderer version gets its own file, and the current version reuses its own
    monkeypatch.setattr(D, "SHAPES_RENDERER", "another-renderer")
    D.shapes(num_episodes=2, episode_length=2, data_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 3
    import matplotlib

    assert D.renderer_version("cubes") == f"{D.CUBES_RENDERER}-matplotlib-{matplotlib.__version__}"


def test_cubes_have_nine_distinct_colours():
    assert len(set(D.CUBE_COLORS)) == 9 and D.CUBE_COLORS[:5] == ["#800080", "#008000", "#ffa500", "#0000ff", "#a52a2a"]


def test_fewer_objects_variant(data_dir):
    ep = D.shapes(num_episodes=20, episode_length=10, present_objects=3, seed=5, data_dir=data_dir)
    assert ep.num_actions == 36  # the training action space is kept
    positions, present, actions = D.block_pushing(20, 10, 9, 3, seed=5)
    assert (present.sum(1) == 3).all()
    assert present[np.arange(20)[:, None], actions // 4].all()  # actions only for present objects
    centres = ep.frames[:, 0, :, 5::10, 5::10].max(axis=1)  # every shape covers its cell centre; no bleed reaches one
    np.testing.assert_array_equal((centres > 0).sum(axis=(1, 2)), 3)  # three occupied cells per image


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

    params = dict(
        num_episodes=5, episode_length=4, num_objects=9, present_objects=9, seed=3, renderer=D.renderer_version("shapes")
    )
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
    assert not list(tmp_path.iterdir())  # no broken cache to be loaded later, and no temporary file either


@pytest.mark.parametrize("how", ["read-only", "full", "under-a-file", "name-too-long"])
def test_unwritable_cache_keeps_the_data_in_memory(how, tmp_path, monkeypatch, capsys):
    """A cache that cannot be written (was an OSError traceback from the write): the data built is returned, with one
    warning line naming the cache, and nothing is left in the folder."""
    expected = D.shapes(num_episodes=3, episode_length=2, data_dir=tmp_path / "writable")
    capsys.readouterr()
    data_dir = tmp_path / "cache"
    if how == "under-a-file":
        (tmp_path / "file").write_text("")
        data_dir = tmp_path / "file" / "cache"
    elif how == "name-too-long":  # the file system refuses the name itself: looking for the cache must not raise either
        data_dir = tmp_path / ("x" * 300)
    else:
        data_dir.mkdir()
        code = errno.EROFS if how == "read-only" else errno.ENOSPC

        def refused(f, **arrays):
            f.write(b"half a cache")  # the temporary file exists: it must go
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(np, "savez", refused)
    data = D.shapes(num_episodes=3, episode_length=2, data_dir=data_dir)
    np.testing.assert_array_equal(data.frames, expected.frames)
    np.testing.assert_array_equal(data.actions, expected.actions)
    (line,) = capsys.readouterr().err.strip().splitlines()[-1:]
    assert (
        line.startswith(f"warning: cannot write the dataset cache {data_dir}/shapes-") and "using the data in memory" in line
    )
    why = {"read-only": "Read-only file system", "full": "No space left on device", "under-a-file": "Not a directory"}
    why = {**why, "name-too-long": "File name too long"}[how]
    assert f"({why})" in line
    assert not os.path.exists(data_dir) or not list(data_dir.iterdir())


def test_bad_dsprites_file_and_movi_frames_name_the_file(tmp_path):
    """The errors that cwm_plsm.py turns into one line naming the flag start with the offending file's path."""
    from PIL import Image

    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match=rf"^{tmp_path / 'junk.npz'}: not a dSprites .npz with an imgs array"):
        D.dsprites(num_episodes=2, episode_length=2, data_dir=tmp_path, dsprites_path=tmp_path / "junk.npz")
    video = tmp_path / "movi" / "train" / "v"
    video.mkdir(parents=True)
    for i in range(7):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(video / f"{i}.png")
    (video / "3.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=rf"^{video / '3.png'}: not a readable image \(UnidentifiedImageError\)$"):
        D.movi(tmp_path / "movi", "train", episode_length=3, data_dir=tmp_path)
    with pytest.raises(ValueError, match=rf"^{video}: 7 frames, and a video needs at least 24$"):
        D.movi(tmp_path / "movi", "train", episode_length=20, data_dir=tmp_path)
    assert not list(tmp_path.glob("*.npz.*"))  # no cache or temporary file of a failed build


def test_progress_gives_its_eta(capsys):
    bar = D.Progress("rendering", 4)
    bar.update(4)
    err = capsys.readouterr().err
    assert err.startswith("\rrendering: 4/4 (") and err.endswith("/s, ETA 0:00:00)\n"), err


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
