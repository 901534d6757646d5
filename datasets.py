# docs: docs/cwm_plsm.md#datasets
"""Offline transition datasets for the PLSM contrastive world-model experiments (Saanum et al. 2024, Sec. 4).

This is the one module the scripts share. Every dataset is a function that returns an ``Episodes`` record of numpy
arrays, is deterministic given its seed, and is cached under a data directory keyed by every generation parameter.

Storage is compact: one uint8 frame per time step and episode, ``frames[e, i]`` of shape ``(C, H, W)``. The
observation at step ``t`` stacks ``stack`` frames newest first, as c-swm does for Atari (``concat(f_t, f_{t-1})``):
``obs_t = concat(frames[e, t + stack - 1], ..., frames[e, t])``. An episode of ``T`` transitions holds
``T + stack`` frames and ``T`` actions; action ``actions[e, t]`` takes ``obs_t`` to ``obs_{t+1}``.
"""

from __future__ import annotations

import colorsys
import contextlib
import hashlib
import json
import os
import sys
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CACHE_VERSION = 1  # bump when a generator's output changes, so old caches are not reused
# The grid worlds' renderers, in their cache keys (see renderer_version); bump on any change to their pixels.
SHAPES_RENDERER = "cswm-polygon-1"  # c-swm's skimage shapes: 11 x 11 squares and triangles that bleed 1 px
CUBES_RENDERER = "cswm-voxels-1"  # c-swm's matplotlib voxels view, composited from per-cell layers
GRID = 5  # c-swm's BlockPushing grid is 5 x 5 cells of 10 px: 50 x 50 images
CELL = 10
DIRECTIONS = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)])  # (row, col) steps: up, right, down, left, as c-swm
# c-swm colours shapes with matplotlib's Set1 at i / 9, which for 9 objects is Set1's 9 entries in order.
SET1 = ["#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#ffff33", "#a65628", "#f781bf", "#999999"]
# c-swm's five cube colours (purple, green, orange, blue, brown), then four more so that 9 cubes are distinct.
CUBE_COLORS = ["#800080", "#008000", "#ffa500", "#0000ff", "#a52a2a", "#ff0000", "#00ffff", "#ffd700", "#ff00ff"]
ATARI = {  # c-swm's Atari protocol: game id, frameskip, warm-start steps, rows kept by the crop
    "pong": ("ALE/Pong-v5", 4, 58, (35, 190)),
    "spaceinvaders": ("ALE/SpaceInvaders-v5", 3, 50, (30, 200)),
}
# dSprites' factor grid: 3 shapes, 6 scales in [0.5, 1], 40 orientations in [0, 2 pi], 32 x 32 positions.
DSPRITES_LEVELS = {"x": 32, "y": 32, "scale": 6, "rotation": 40}
DSPRITES_STEPS = {"x": 2, "y": 2, "scale": 1, "rotation": 2}  # levels moved by one action
DSPRITES_FACTORS = ("x", "y", "scale", "rotation")


@dataclass
class Episodes:
    """A set of episodes of equal length, stored as uint8 frames."""

    frames: np.ndarray
    """uint8 ``(E, T + stack, C, H, W)``"""
    actions: np.ndarray
    """int64 ``(E, T)``; all zeros for action-free data"""
    num_actions: int
    """size of the discrete action space; 0 for action-free data"""
    stack: int
    """frames per observation"""
    factors: np.ndarray | None = None
    """float32 ``(E, T + stack, num_sprites, 4)`` ground-truth factor levels (x, y, scale, rotation), dsprites only"""

    @property
    def num_episodes(self) -> int:
        return self.frames.shape[0]

    @property
    def episode_length(self) -> int:
        return self.actions.shape[1]

    @property
    def obs_shape(self) -> tuple:
        _, _, c, h, w = self.frames.shape
        return (c * self.stack, h, w)

    def observations(self, t: int) -> np.ndarray:
        """uint8 ``(E, C * stack, H, W)``: every episode's observation at step ``t``, newest frame first."""
        return np.concatenate([self.frames[:, t + self.stack - 1 - i] for i in range(self.stack)], axis=1)


def default_data_dir() -> Path:
    """``$PLSM_DATA_DIR``, else ``$XDG_CACHE_HOME/plsm``, else ``~/.cache/plsm``."""
    if os.environ.get("PLSM_DATA_DIR"):
        return Path(os.environ["PLSM_DATA_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "plsm"


class Progress:
    """A one-line progress report on stderr, refreshed at most every half second."""

    def __init__(self, desc: str, total: int):
        self.desc, self.total, self.done, self.start, self.last = desc, total, 0, time.time(), 0.0

    def update(self, n: int = 1):
        self.done += n
        now = time.time()
        if now - self.last > 0.5 or self.done >= self.total:
            self.last = now
            rate = self.done / max(now - self.start, 1e-9)
            left = int((self.total - self.done) / max(rate, 1e-9))
            eta, end = f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}", "\n" if self.done >= self.total else ""
            print(f"\r{self.desc}: {self.done}/{self.total} ({rate:.0f}/s, ETA {eta})", end=end, file=sys.stderr, flush=True)


def cached(name: str, params: dict, build: Callable[[], Episodes], data_dir: str | Path | None = None) -> Episodes:
    """Load ``name`` generated with ``params`` from the cache, or build it and write it there atomically.

    A cache that cannot be written (a read-only or full file system, no permission) is not an error: the data built
    is returned with one warning line on stderr, and the next run builds it again. An interrupted or failed write
    leaves no file behind."""
    key = json.dumps({"name": name, "version": CACHE_VERSION, **params}, sort_keys=True, default=str)
    path = Path(data_dir or default_data_dir()) / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"
    if os.path.exists(path):  # os.path: a name too long for the file system is a miss, not a traceback
        try:
            with np.load(path, allow_pickle=False) as f:
                factors = f["factors"] if "factors" in f.files else None
                return Episodes(f["frames"], f["actions"], int(f["num_actions"]), int(f["stack"]), factors)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:  # a cache corrupted outside our atomic writes
            print(f"dataset cache {path} is unreadable ({err}); rebuilding it", file=sys.stderr)
    data = build()
    arrays = dict(frames=data.frames, actions=data.actions, num_actions=data.num_actions, stack=data.stack, key=key)
    if data.factors is not None:
        arrays["factors"] = data.factors
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:  # the rename is atomic: no reader ever sees a half-written cache
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as err:
        print(
            f"warning: cannot write the dataset cache {path} ({err.strerror or err}); using the data in memory, which "
            "the next run generates again (a writable --data-dir or $PLSM_DATA_DIR keeps it)",
            file=sys.stderr,
        )
    finally:  # a failed or interrupted (KeyboardInterrupt, SystemExit) write removes its temporary file
        with contextlib.suppress(OSError):
            tmp.unlink()
    return data


def _hex_rgb(colors: list[str]) -> np.ndarray:
    return np.array([[int(c[i : i + 2], 16) for i in (1, 3, 5)] for c in colors], dtype=np.float32) / 255.0


# ---------- Grid worlds: c-swm's BlockPushing (shapes and cubes)


def push(pos: np.ndarray, present: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """One BlockPushing step for a batch: positions ``(E, K, 2)``, presence ``(E, K)``, actions ``(E,)``.

    Action ``a`` moves object ``a // 4`` one cell in direction ``a % 4``; a move off the grid or into a cell held
    by a present object is a no-op (c-swm has no pushing chains).
    """
    rows = np.arange(len(pos))
    obj, d = actions // 4, actions % 4
    target = pos[rows, obj] + DIRECTIONS[d]
    inside = np.all((target >= 0) & (target < GRID), axis=1)
    occupied = np.any(np.all(pos == target[:, None], axis=2) & present, axis=1)
    move = inside & ~occupied
    new = pos.copy()
    new[rows[move], obj[move]] = target[move]
    return new


def block_pushing(num_episodes: int, episode_length: int, num_objects: int, present_objects: int, seed: int):
    """Simulate BlockPushing (see ``push``): positions ``(E, T + 1, K, 2)``, presence ``(E, K)``, actions ``(E, T)``.

    Actions are uniform over the present objects' moves, so with all objects present the policy is c-swm's uniform
    random one; absent objects are never moved, never drawn and never block.
    """
    if not 1 <= num_objects <= GRID * GRID - 1:
        raise ValueError(f"num_objects must be in [1, {GRID * GRID - 1}], got {num_objects}")
    if not 1 <= present_objects <= num_objects:
        raise ValueError(f"present_objects must be in [1, num_objects={num_objects}], got {present_objects}")
    rng = np.random.default_rng(seed)
    E, T, K = num_episodes, episode_length, num_objects
    cells = np.argsort(rng.random((E, GRID * GRID)), axis=1)[:, :K]  # distinct cells per episode
    pos = np.stack([cells // GRID, cells % GRID], axis=-1)
    present = np.zeros((E, K), dtype=bool)
    chosen = np.argsort(rng.random((E, K)), axis=1)[:, :present_objects]
    np.put_along_axis(present, chosen, True, axis=1)
    obj = chosen[np.arange(E)[:, None], rng.integers(0, present_objects, (E, T))]
    actions = obj * 4 + rng.integers(0, 4, (E, T))
    positions = np.empty((E, T + 1, K, 2), dtype=np.int64)
    positions[:, 0] = pos
    for t in range(T):
        positions[:, t + 1] = push(positions[:, t], present, actions[:, t])
    return positions, present, actions.astype(np.int64)


def _occupancy(positions: np.ndarray, present: np.ndarray) -> np.ndarray:
    """``(N, 25)`` object index per cell, -1 where empty, for positions ``(N, K, 2)`` and presence ``(N, K)``."""
    n, k, _ = positions.shape
    grid = np.full((n, GRID * GRID), -1, dtype=np.int64)
    rows, objs = np.nonzero(present)
    grid[rows, positions[rows, objs, 0] * GRID + positions[rows, objs, 1]] = objs
    return grid


def polygon_mask(rows, cols, size: int) -> np.ndarray:
    """bool ``(size, size)``: the pixels whose centres lie inside the polygon or on its boundary.

    This is skimage.draw.polygon's rule, which c-swm draws its squares and triangles with: a polygon through integer
    pixel coordinates keeps its boundary pixels, so a 10-px wide square covers 11 x 11 pixels.
    """
    r, c = np.mgrid[0:size, 0:size].astype(np.float64)
    n, inside, on_edge = len(rows), np.zeros((size, size), bool), np.zeros((size, size), bool)
    for i in range(n):
        r0, c0, r1, c1 = rows[i], cols[i], rows[(i + 1) % n], cols[(i + 1) % n]
        cross = (r1 - r0) * (c - c0) - (c1 - c0) * (r - r0)
        between = (min(r0, r1) <= r) & (r <= max(r0, r1)) & (min(c0, c1) <= c) & (c <= max(c0, c1))
        on_edge |= (np.abs(cross) < 1e-9) & between
        # even-odd crossings of the ray to the right of each pixel centre, half-open in r so vertices count once
        if r0 != r1:
            spans = (min(r0, r1) <= r) & (r < max(r0, r1))
            inside ^= spans & (c < c0 + (r - r0) * (c1 - c0) / (r1 - r0))
    return inside | on_edge


def shape_masks() -> list[np.ndarray]:
    """c-swm's three shapes as bool masks of 11 x 11 pixels, anchored at a cell's top-left pixel.

    A circle of radius 5 around the cell centre (skimage's old ``circle``: strictly inside), the triangle and the
    square of ``polygon_mask`` through the cell's corners, which reach 1 px into the cells below and to the right.
    """
    r, c = np.mgrid[0 : CELL + 1, 0 : CELL + 1]
    circle = (r - CELL // 2) ** 2 + (c - CELL // 2) ** 2 < (CELL // 2) ** 2
    triangle = polygon_mask([0, CELL, CELL], [CELL // 2, 0, CELL], CELL + 1)
    square = polygon_mask([0, CELL, CELL, 0], [0, 0, CELL, CELL], CELL + 1)
    return [circle, triangle, square]


def render_shapes(grid: np.ndarray, num_objects: int) -> np.ndarray:
    """uint8 ``(N, 3, 50, 50)`` frames for occupancy ``(N, 25)``, drawn as c-swm draws them.

    Object ``k`` is a circle, triangle or square by ``k % 3`` in Set1's colour ``k``. Objects are painted in index
    order, so where a triangle or square bleeds into a neighbour's cell the later object wins, and the bleed past
    the image border is clipped, as skimage does.
    """
    n, size = grid.shape[0], GRID * CELL
    # Painting in index order is the same as keeping, per pixel, the largest index of the objects that cover it.
    tiles = np.full((num_objects + 1, CELL + 1, CELL + 1), -1, dtype=np.int8)  # the last tile: an empty cell
    for k, mask in zip(range(num_objects), shape_masks() * num_objects):
        tiles[k][mask] = k
    label = np.full((n, size + 1, size + 1), -1, dtype=np.int8)  # one spare row and column for the bleed
    for cell in range(GRID * GRID):
        r0, c0 = cell // GRID * CELL, cell % GRID * CELL
        box = label[:, r0 : r0 + CELL + 1, c0 : c0 + CELL + 1]
        np.maximum(box, tiles[grid[:, cell]], out=box)
    palette = np.zeros((num_objects + 1, 3), dtype=np.uint8)  # label -1 indexes the black last entry
    palette[:num_objects] = np.round(_hex_rgb(SET1 * (num_objects // len(SET1) + 1))[:num_objects] * 255)
    label = label[:, :size, :size]
    return np.stack([palette[:, ch][label] for ch in range(3)], axis=1)


def _cube_scene(cells: list[tuple[int, int]], colors: list, transparent: bool = False) -> tuple[np.ndarray, dict]:
    """c-swm's cubes scene drawn by matplotlib: uint8 RGBA ``(240, 490, 4)`` before its resize to 50 x 50, and
    matplotlib's painting key per voxel (it paints the largest first).

    c-swm puts a voxel at ``(row, col, 0)`` of a 5 x 5 x 5 grid for each object and draws it with ``Axes3D.voxels``
    (black edges, a grey floor pane, white side panes, no ticks) on matplotlib's default 640 x 480 figure, with the
    axes filling the figure (``Axes3D(fig)`` of its matplotlib); the axes limits are the grid's, 0 to 5, as its
    matplotlib had them. Then it crops rows 215:455 and columns 80:570. ``transparent`` leaves out the figure, the
    panes and the axes lines, so that one cube can be composited over the others.
    """
    import matplotlib.style
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with matplotlib.style.context("default"):  # independent of the user's rcParams
        fig = Figure(figsize=(6.4, 4.8), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_axes((0, 0, 1, 1), projection="3d")
        ax.zaxis.set_pane_color((0.5, 0.5, 0.5, 1.0))
        ax.xaxis.set_pane_color((1.0, 1.0, 1.0, 1.0))
        ax.yaxis.set_pane_color((1.0, 1.0, 1.0, 1.0))
        ax.zaxis.line.set_linewidth(0.0)
        ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
        filled = np.zeros((GRID, GRID, GRID), dtype=bool)
        facecolors = np.empty(filled.shape, dtype=object)
        for (row, col), color in zip(cells, colors):
            filled[row, col, 0], facecolors[row, col, 0] = True, color
        polys = ax.voxels(filled, facecolors=facecolors, edgecolor="k")
        ax.set_xlim(0, GRID), ax.set_ylim(0, GRID), ax.set_zlim(0, GRID)
        if transparent:
            fig.patch.set_alpha(0.0)
            ax.patch.set_alpha(0.0)
            ax.set_axis_off()
        fig.canvas.draw()
        image = np.array(fig.canvas.buffer_rgba())[215:455, 80:570]
        depth = {cell: p.do_3d_projection() for cell, p in polys.items()}  # matplotlib's own painting key
    return image, depth


def _resize(channel: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(channel.astype(np.float32), mode="F").resize((size, size), Image.Resampling.LANCZOS))


def cube_layers(size: int = 50):
    """The cubes scene's pieces, drawn once with matplotlib as c-swm draws a frame (see ``_cube_scene``).

    Returns the empty board ``(H, W, 3)`` in [0, 1], and per cell the white cube's colour weight ``(25, H, W)``
    (matplotlib shades a face by multiplying its colour, so a cube of colour ``c`` adds ``c * weight``) and its
    alpha ``(25, H, W)``, all resized to ``size`` with Lanczos as c-swm resizes its frames, and the cells in
    matplotlib's painting order (far first). ``render_cubes`` composites them.
    """
    from PIL import Image

    empty, _ = _cube_scene([], [])
    background = np.asarray(Image.fromarray(empty[..., :3]).resize((size, size), Image.Resampling.LANCZOS)) / 255.0
    weight = np.zeros((GRID * GRID, size, size), np.float32)
    alpha, depth = np.zeros_like(weight), []
    for cell in range(GRID * GRID):
        rgba, d = _cube_scene([divmod(cell, GRID)], ["white"], transparent=True)
        a = rgba[..., 3] / 255.0
        weight[cell] = _resize(rgba[..., 0] / 255.0 * a, size)  # premultiplied: the edges are black
        alpha[cell] = _resize(a, size)
        depth.append(d[(*divmod(cell, GRID), 0)])
    order = np.argsort(depth)[::-1].copy()  # matplotlib draws the largest depth first
    return background.astype(np.float32), weight, alpha, order


def render_cubes(grid: np.ndarray, layers=None) -> np.ndarray:
    """uint8 ``(N, 3, 50, 50)`` frames for occupancy ``(N, 25)``, compositing pre-rendered cubes back to front."""
    background, weight, alpha, order = layers if layers is not None else cube_layers()
    colors = _hex_rgb(CUBE_COLORS * (grid.max(initial=0) // len(CUBE_COLORS) + 1))
    n = grid.shape[0]
    out = np.empty((n, 3, *background.shape[:2]), dtype=np.uint8)
    boxes = []
    for cell in range(GRID * GRID):
        r, c = np.nonzero(np.abs(alpha[cell]) > 1e-4)
        boxes.append((r.min(), r.max() + 1, c.min(), c.max() + 1))
    for start in range(0, n, 2048):
        g = grid[start : start + 2048]
        img = np.broadcast_to(background, (len(g), *background.shape)).copy()
        for cell in order:
            idx = np.nonzero(g[:, cell] >= 0)[0]
            if len(idx) == 0:
                continue
            r0, r1, c0, c1 = boxes[cell]
            a = alpha[cell, r0:r1, c0:c1, None]
            rgb = colors[g[idx, cell]][:, None, None, :] * weight[cell, r0:r1, c0:c1, None]
            img[idx, r0:r1, c0:c1] = rgb + (1.0 - a) * img[idx, r0:r1, c0:c1]
        out[start : start + len(g)] = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8).transpose(0, 3, 1, 2)
    return out


def renderer_version(kind: str) -> str:
    """The grid-world renderer's identity, part of the cache key: a cache drawn by another renderer is never reused.

    Cubes include matplotlib's version, which draws their layers.
    """
    if kind == "cubes":
        import matplotlib

        return f"{CUBES_RENDERER}-matplotlib-{matplotlib.__version__}"
    return SHAPES_RENDERER


def _grid_world(kind: str, num_episodes, episode_length, num_objects, present_objects, seed, data_dir) -> Episodes:
    present_objects = num_objects if present_objects is None else present_objects
    params = dict(num_episodes=num_episodes, episode_length=episode_length, num_objects=num_objects, seed=seed)
    params |= dict(present_objects=present_objects, renderer=renderer_version(kind))

    def build():
        positions, present, actions = block_pushing(num_episodes, episode_length, num_objects, present_objects, seed)
        E, L, K, _ = positions.shape
        grid = _occupancy(positions.reshape(E * L, K, 2), np.repeat(present, L, axis=0))
        # about half the steps are no-ops (blocked or off the grid) and repeat a state: draw each state once
        states, index = np.unique(grid, axis=0, return_inverse=True)
        layers = cube_layers() if kind == "cubes" else None
        drawn = np.empty((len(states), 3, GRID * CELL, GRID * CELL), dtype=np.uint8)
        bar = Progress(f"rendering {kind} ({num_episodes} episodes, {len(states)} distinct states)", len(states))
        for s in range(0, len(states), 16384):
            g = states[s : s + 16384]
            drawn[s : s + len(g)] = render_cubes(g, layers) if kind == "cubes" else render_shapes(g, num_objects)
            bar.update(len(g))
        frames = drawn[index.reshape(-1)].reshape(E, L, *drawn.shape[1:])
        return Episodes(frames, actions, 4 * num_objects, 1)

    return cached(kind, params, build, data_dir)


def shapes(num_episodes=1000, episode_length=100, num_objects=9, present_objects=None, seed=1, data_dir=None):
    """2D shapes BlockPushing (c-swm): ``num_objects`` circles, triangles and squares on a 5 x 5 grid, 50 x 50 RGB.

    ``present_objects < num_objects`` gives the paper's fewer-objects generalization set: only that many (random)
    objects appear and are acted on, while the action space stays ``4 * num_objects``.
    """
    return _grid_world("shapes", num_episodes, episode_length, num_objects, present_objects, seed, data_dir)


def cubes(num_episodes=1000, episode_length=100, num_objects=9, present_objects=None, seed=1, data_dir=None):
    """3D cubes BlockPushing (c-swm): matplotlib voxels on a grey floor, squashed to 50 x 50 RGB. See ``shapes``.

    Cubes 0-4 have c-swm's colours; c-swm has only five, so cubes 5-8 are red, cyan, gold and magenta.
    """
    return _grid_world("cubes", num_episodes, episode_length, num_objects, present_objects, seed, data_dir)


# ---------- Atari: c-swm's Pong and Space Invaders protocol on ale-py


def atari(game: str, num_episodes=1000, episode_length=10, seed=1, data_dir=None) -> Episodes:
    """c-swm's Atari data: random warm start, then ``episode_length`` random transitions, two stacked frames.

    ``ALE/Pong-v5`` (frameskip 4, 58 warm-start steps) or ``ALE/SpaceInvaders-v5`` (frameskip 3, 50 steps), both
    without sticky actions, as the Deterministic-v4 ids c-swm used. After the warm start c-swm takes one NOOP, so
    an episode's frames are: the frame after warm-up, the frame after the NOOP, then one per action. Frames are
    cropped to the rows c-swm keeps and resized to 50 x 50 with Lanczos (PIL's former ANTIALIAS).
    """
    if game not in ATARI:
        raise ValueError(f"unknown Atari game {game!r}; choose from {sorted(ATARI)}")
    env_id, frameskip, warmstart, (top, bottom) = ATARI[game]
    params = dict(game=game, num_episodes=num_episodes, episode_length=episode_length, seed=seed)

    def build():
        import ale_py
        import gymnasium as gym
        from PIL import Image

        gym.register_envs(ale_py)
        env = gym.make(env_id, frameskip=frameskip, repeat_action_probability=0.0, full_action_space=False)
        env.action_space.seed(seed)

        def crop(frame):
            img = Image.fromarray(frame[top:bottom]).resize((50, 50), Image.Resampling.LANCZOS)
            return np.asarray(img).transpose(2, 0, 1)

        frames = np.empty((num_episodes, episode_length + 2, 3, 50, 50), dtype=np.uint8)
        actions = np.empty((num_episodes, episode_length), dtype=np.int64)
        bar = Progress(f"generating {game} ({num_episodes} episodes)", num_episodes)
        for e in range(num_episodes):
            ob, _ = env.reset(seed=seed if e == 0 else None)
            for _ in range(warmstart):
                ob, *_ = env.step(env.action_space.sample())
            frames[e, 0] = crop(ob)
            ob, *_ = env.step(0)
            frames[e, 1] = crop(ob)
            for t in range(episode_length):
                actions[e, t] = env.action_space.sample()
                ob, _, terminated, truncated, _ = env.step(actions[e, t])
                frames[e, t + 2] = crop(ob)
                if (terminated or truncated) and t < episode_length - 1:
                    raise RuntimeError(f"{env_id} ended after {t + 1} recorded steps; lower episode_length")
            bar.update()
        env.close()
        return Episodes(frames, actions, int(env.action_space.n), 2)

    return cached(f"atari-{game}", params, build, data_dir)


# ---------- dSprites-4: four sprites whose factors follow a random walk driven by the actions


def dsprites_action(a: int) -> tuple[int, str, int]:
    """Action ``a`` in ``[0, 8 * num_sprites)``: sprite ``a // 8``, factor ``(a // 2) % 4``, direction -1 or +1."""
    return a // 8, DSPRITES_FACTORS[(a // 2) % 4], 1 if a % 2 else -1


def _dsprites_patches(size: int = 64, patch: int = 25) -> np.ndarray:
    """bool ``(3, 6, 40, patch, patch)`` procedural masks: square, ellipse, heart at every scale and orientation."""
    c = (np.arange(patch) - (patch - 1) / 2) / size  # pixel offsets from the sprite centre, in image units
    y, x = np.meshgrid(c, c, indexing="ij")
    scales = np.linspace(0.5, 1.0, 6)
    angles = np.linspace(0.0, 2 * np.pi, 40)
    out = np.zeros((3, 6, 40, patch, patch), dtype=bool)
    for i, s in enumerate(scales):
        for j, th in enumerate(angles):
            u = (np.cos(th) * x + np.sin(th) * y) / (0.17 * s)  # rotate into the sprite's frame; 0.17: half-size at 1
            v = (-np.sin(th) * x + np.cos(th) * y) / (0.17 * s)
            out[0, i, j] = (np.abs(u) <= 0.75) & (np.abs(v) <= 0.75)
            out[1, i, j] = u**2 + (v / 0.5) ** 2 <= 1.0
            hx, hy = 1.2 * u, -1.2 * v + 0.15
            out[2, i, j] = (hx**2 + hy**2 - 1) ** 3 - hx**2 * hy**3 <= 0
    return out


def dsprites(num_episodes=1000, episode_length=100, num_sprites=4, seed=1, data_dir=None, dsprites_path=None):
    """dSprites-4: ``num_sprites`` coloured sprites on black, 64 x 64 RGB, moved by ``8 * num_sprites`` actions.

    Each episode draws every sprite's shape (square, ellipse, heart), colour (a random saturated hue) and starting
    factor levels on dSprites' grid. Action ``a`` changes one factor of one sprite by one step: sprite ``a // 8``,
    factor ``(a // 2) % 4`` of (x, y, scale, rotation), direction ``-1`` for even ``a`` and ``+1`` for odd; a step
    is 2 levels for x, y and rotation and 1 for scale, and a step past the grid's edge is a no-op. Uniform random
    actions make the factors a random walk within the episode; colour and shape vary only across episodes. Later
    sprites are drawn over earlier ones.

    The sprites are rendered procedurally. With ``dsprites_path``, the masks come from the real
    ``dsprites_ndarray_co1sh3sc6or40x32y32_64x64.npz`` instead.
    """
    params = dict(num_episodes=num_episodes, episode_length=episode_length, num_sprites=num_sprites, seed=seed)
    params["source"] = str(dsprites_path) if dsprites_path else "procedural"
    if dsprites_path is not None and not Path(dsprites_path).is_file():
        raise FileNotFoundError(f"dsprites_path {dsprites_path} is not a file; give dsprites_ndarray_*.npz")

    def build():
        rng = np.random.default_rng(seed)
        E, T, S = num_episodes, episode_length, num_sprites
        levels = np.array([DSPRITES_LEVELS[f] for f in DSPRITES_FACTORS])
        steps = np.array([DSPRITES_STEPS[f] for f in DSPRITES_FACTORS])
        factors = np.empty((E, T + 1, S, 4), dtype=np.int64)
        factors[:, 0] = rng.integers(0, levels, (E, S, 4))
        actions = rng.integers(0, 8 * S, (E, T))
        rows = np.arange(E)
        for t in range(T):
            f = factors[:, t].copy()
            sprite, factor, sign = actions[:, t] // 8, (actions[:, t] // 2) % 4, np.where(actions[:, t] % 2, 1, -1)
            new = f[rows, sprite, factor] + sign * steps[factor]
            ok = (new >= 0) & (new < levels[factor])
            f[rows[ok], sprite[ok], factor[ok]] = new[ok]
            factors[:, t + 1] = f
        shape = rng.integers(0, 3, (E, S))
        hue = rng.random((E, S))
        color = np.array([colorsys.hsv_to_rgb(h, 1.0, 1.0) for h in hue.ravel()]).reshape(E, S, 3)
        color = np.round(color * 255).astype(np.uint8)
        frames = np.zeros((E, T + 1, 64, 64, 3), dtype=np.uint8)
        if dsprites_path is not None:
            try:
                with np.load(dsprites_path, allow_pickle=False) as f:
                    imgs = f["imgs"]  # (737280, 64, 64): index = shape, scale, orientation, posX, posY (row-major)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
                raise ValueError(f"{dsprites_path}: not a dSprites .npz with an imgs array ({type(err).__name__})") from err
            if imgs.shape != (737280, 64, 64):
                raise ValueError(f"{dsprites_path}: its imgs array has shape {imgs.shape}, not dSprites' (737280, 64, 64)")
        else:
            patches = _dsprites_patches()
            P = patches.shape[-1]
            k = np.arange(P)
        bar = Progress(f"rendering dsprites ({E} episodes)", E)
        for e0 in range(0, E, 64):
            fr = frames[e0 : e0 + 64]  # a view: drawing into it fills ``frames``
            n = len(fr)
            for s in range(S):
                fx, fy, fs, fo = (factors[e0 : e0 + n, :, s, i] for i in range(4))
                sh = np.broadcast_to(shape[e0 : e0 + n, s, None], fx.shape)
                if dsprites_path is not None:
                    mask = imgs[(((sh * 6 + fs) * 40 + fo) * 32 + fx) * 32 + fy].astype(bool)  # posX is the column
                else:
                    canvas = np.zeros((n, T + 1, 64 + P, 64 + P), dtype=bool)
                    cx = np.round(64 * (0.2 + 0.6 * fx / 31)).astype(np.int64)  # centres stay well inside the image
                    cy = np.round(64 * (0.2 + 0.6 * fy / 31)).astype(np.int64)
                    e_i, t_i = np.meshgrid(np.arange(n), np.arange(T + 1), indexing="ij")
                    rows, cols = cy[..., None, None] + k[:, None], cx[..., None, None] + k[None, :]
                    canvas[e_i[..., None, None], t_i[..., None, None], rows, cols] = patches[sh, fs, fo]
                    mask = canvas[:, :, P // 2 : P // 2 + 64, P // 2 : P // 2 + 64]
                fr[mask] = np.broadcast_to(color[e0 : e0 + n, s, None, None, None], fr.shape)[mask]
            bar.update(n)
        return Episodes(frames.transpose(0, 1, 4, 2, 3).copy(), actions.astype(np.int64), 8 * S, 1, factors.astype(np.float32))

    return cached("dsprites", params, build, data_dir)


def add_pixel_noise(frames: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """Gaussian pixel noise of std ``sigma`` (pixel values in [0, 1]) on uint8 frames, clipped to [0, 1].

    The paper's robustness test (Sec. 4.2) corrupts dSprites test images with sigma 0.1 and 0.2 and does not say
    whether it clips; we clip, so that corrupted frames are valid images, and quantize back to uint8.
    """
    rng = np.random.default_rng(seed)
    noisy = frames.astype(np.float32) + rng.normal(0.0, sigma * 255.0, frames.shape).astype(np.float32)
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)


# ---------- Action-free data: bouncing balls (a stand-in for MOVi-E) and exported MOVi-E frames


def bouncing(num_episodes=1000, episode_length=20, num_balls=4, size=64, seed=1, data_dir=None) -> Episodes:
    """Bouncing balls: a STAND-IN for MOVi-E, which needs Kubric / TFDS data that cannot be had offline.

    ``num_balls`` coloured discs of random radius and velocity move in a box with elastic collisions (mass grows
    with area) and reflecting walls. There are no actions. Observations stack 4 frames, as the paper does for
    MOVi-E; the default 20 transitions per episode give 24 frames, MOVi-E's video length.
    """
    stack = 4
    params = dict(num_episodes=num_episodes, episode_length=episode_length, num_balls=num_balls, size=size, seed=seed)

    def build():
        rng = np.random.default_rng(seed)
        E, B, L, sub = num_episodes, num_balls, episode_length + stack, 4
        radius = rng.uniform(0.06, 0.1, (E, B))
        mass = radius**2
        pos = rng.uniform(0.15, 0.85, (E, B, 2))
        vel = rng.normal(0.0, 0.03, (E, B, 2))
        color = np.array([colorsys.hsv_to_rgb((b + 0.5 * rng.random()) / B, 0.9, 1.0) for b in range(B)])
        traj = np.empty((E, L, B, 2))
        for t in range(L):
            traj[:, t] = pos
            for _ in range(sub):
                pos = pos + vel / sub
                low, high = pos < radius[..., None], pos > 1 - radius[..., None]
                vel = np.where(low | high, -vel, vel)
                pos = np.clip(pos, radius[..., None], 1 - radius[..., None])
                for i in range(B):
                    for j in range(i + 1, B):
                        d = pos[:, j] - pos[:, i]
                        dist = np.linalg.norm(d, axis=-1, keepdims=True)
                        n = d / np.maximum(dist, 1e-9)
                        approach = np.sum((vel[:, i] - vel[:, j]) * n, axis=-1, keepdims=True)
                        hit = (dist < radius[:, i, None] + radius[:, j, None]) & (approach > 0)
                        mi, mj = mass[:, i, None], mass[:, j, None]
                        impulse = np.where(hit, 2 * approach / (mi + mj), 0.0) * n
                        vel[:, i] -= mj * impulse
                        vel[:, j] += mi * impulse
        c = (np.arange(size) + 0.5) / size
        frames = np.zeros((E, L, size, size, 3), dtype=np.float32)
        for b in range(B):
            dy = c[None, None, :, None] - traj[:, :, b, 1, None, None]
            dx = c[None, None, None, :] - traj[:, :, b, 0, None, None]
            inside = dx**2 + dy**2 <= radius[:, b, None, None, None] ** 2
            frames[inside] = color[b]
        frames = np.round(frames * 255).astype(np.uint8).transpose(0, 1, 4, 2, 3).copy()
        return Episodes(frames, np.zeros((E, episode_length), dtype=np.int64), 0, stack)

    return cached("bouncing", params, build, data_dir)


def movi(movi_dir, split="train", episode_length=20, size=64, data_dir=None) -> Episodes:
    """MOVi-E from exported frames: ``{movi_dir}/{split}/<video>/<frame>.png``, frames sorted by file name.

    Each video must hold at least ``episode_length + 4`` frames; the first ``episode_length + 4`` are used,
    resized to ``size`` x ``size``. Observations stack 4 frames, as the paper does. There are no actions.
    """
    root = Path(movi_dir) / split if movi_dir else None
    if root is None or not root.is_dir():
        raise FileNotFoundError(
            f"movi needs exported MOVi-E frames: pass a folder with {split}/<video>/<frame>.png inside "
            f"(got {movi_dir!r}); MOVi-E itself comes from Kubric / TFDS and cannot be downloaded here"
        )
    videos = sorted(p for p in root.iterdir() if p.is_dir())
    if not videos:
        raise FileNotFoundError(f"{root}: no video folders in it")
    stack, L = 4, episode_length + 4
    params = dict(root=str(root.resolve()), videos=len(videos), episode_length=episode_length, size=size)

    def build():
        from PIL import Image

        frames = np.empty((len(videos), L, 3, size, size), dtype=np.uint8)
        bar = Progress(f"reading MOVi-E {split}", len(videos))
        for e, video in enumerate(videos):
            files = sorted(f for f in video.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
            if len(files) < L:
                raise ValueError(f"{video}: {len(files)} frames, and a video needs at least {L}")
            for i, f in enumerate(files[:L]):
                try:
                    img = Image.open(f).convert("RGB").resize((size, size), Image.Resampling.LANCZOS)
                except (OSError, ValueError) as err:  # PIL's UnidentifiedImageError is an OSError
                    raise ValueError(f"{f}: not a readable image ({type(err).__name__})") from err
                frames[e, i] = np.asarray(img).transpose(2, 0, 1)
            bar.update()
        return Episodes(frames, np.zeros((len(videos), episode_length), dtype=np.int64), 0, stack)

    return cached(f"movi-{split}", params, build, data_dir)


# ---------- Small worlds for the latent pictures: a heart (fig:demo), a dot beside a wall (fig:regularization)

MOVES9 = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)])  # 8 moves and a stay (action 4)


def _agent_grid(num_episodes, episode_length, grid, moves, blocked, seed):
    """A single agent on a ``grid`` x ``grid`` board; a move off the board or into a ``blocked`` cell is a no-op."""
    rng = np.random.default_rng(seed)
    free = np.argwhere(~blocked)
    pos = free[rng.integers(0, len(free), num_episodes)]
    actions = rng.integers(0, len(moves), (num_episodes, episode_length))
    positions = np.empty((num_episodes, episode_length + 1, 2), dtype=np.int64)
    positions[:, 0] = pos
    for t in range(episode_length):
        target = pos + moves[actions[:, t]]
        inside = np.all((target >= 0) & (target < grid), axis=1)
        ok = inside.copy()
        ok[inside] = ~blocked[target[inside, 0], target[inside, 1]]
        pos = np.where(ok[:, None], target, pos)
        positions[:, t + 1] = pos
    return positions, actions


def heart(num_episodes=1000, episode_length=20, grid=12, cell=4, seed=1, data_dir=None) -> Episodes:
    """One heart sprite on an open ``grid`` x ``grid`` board (the paper's fig:demo), ``grid * cell`` px square.

    9 actions: ``MOVES9[a]`` moves the heart one cell in one of 8 directions, or stays (``a = 4``); a move off
    the board is a stay. So a transition changes the position in exactly one of 9 ways.
    """
    params = dict(num_episodes=num_episodes, episode_length=episode_length, grid=grid, cell=cell, seed=seed)

    def build():
        positions, actions = _agent_grid(num_episodes, episode_length, grid, MOVES9, np.zeros((grid, grid), bool), seed)
        c = (np.arange(3 * cell) - (3 * cell - 1) / 2) / (1.1 * cell)  # the heart spans 3 cells, centred on its cell
        y, x = np.meshgrid(c, c, indexing="ij")
        hx, hy = x, -y + 0.125
        sprite = (hx**2 + hy**2 - 1) ** 3 - hx**2 * hy**3 <= 0
        size, pad = grid * cell, cell
        canvas = np.zeros((num_episodes, episode_length + 1, size + 2 * pad, size + 2 * pad), dtype=np.uint8)
        k = np.arange(3 * cell)
        e_i, t_i = np.meshgrid(np.arange(num_episodes), np.arange(episode_length + 1), indexing="ij")
        rows = (positions[..., 0] * cell)[..., None, None] + k[:, None]
        cols = (positions[..., 1] * cell)[..., None, None] + k[None, :]
        canvas[e_i[..., None, None], t_i[..., None, None], rows, cols] = sprite * 255
        frames = canvas[:, :, pad : pad + size, pad : pad + size]
        frames = np.stack([frames, frames // 4, frames // 2], axis=2)  # a red heart
        return Episodes(np.ascontiguousarray(frames), actions, len(MOVES9), 1, positions[:, :, None].astype(np.float32))

    return cached("heart", params, build, data_dir)


def wall_mask(grid: int) -> np.ndarray:
    """The wall: the middle column, leaving two cells open at the top and at the bottom to walk around it."""
    blocked = np.zeros((grid, grid), dtype=bool)
    blocked[2 : grid - 2, grid // 2] = True
    return blocked


def wall(num_episodes=1000, episode_length=20, grid=10, cell=4, seed=1, data_dir=None) -> Episodes:
    """A dot moving up, right, down or left on a ``grid`` x ``grid`` board with a wall in the middle (fig:regularization).

    A move into the wall or off the board is a no-op. The wall is drawn grey, the dot white.
    """
    params = dict(num_episodes=num_episodes, episode_length=episode_length, grid=grid, cell=cell, seed=seed)

    def build():
        blocked = wall_mask(grid)
        positions, actions = _agent_grid(num_episodes, episode_length, grid, DIRECTIONS, blocked, seed)
        board = np.where(blocked, 96, 0).astype(np.uint8)
        cells = np.broadcast_to(board, (num_episodes, episode_length + 1, grid, grid)).copy()
        e_i, t_i = np.meshgrid(np.arange(num_episodes), np.arange(episode_length + 1), indexing="ij")
        cells[e_i, t_i, positions[..., 0], positions[..., 1]] = 255
        frames = cells.repeat(cell, axis=2).repeat(cell, axis=3)
        frames = np.repeat(frames[:, :, None], 3, axis=2)
        return Episodes(np.ascontiguousarray(frames), actions, 4, 1, positions[:, :, None].astype(np.float32))

    return cached("wall", params, build, data_dir)


# ---------- Background videos for distracting DeepMind Control (repo_plsm.py; docs: docs/repo_plsm.md#backgrounds)
# A background source is a list of grayscale uint8 videos, each of shape (T, H, W). repo_plsm.py advances the video
# one frame per env step (as RePo and the Distracting Control Suite) and pastes the current frame into the pixels
# that MuJoCo's segmentation rendering marks as skybox or floor. The sources:
# procedural (generated here, deterministic, cached), davis (a DAVIS 2017 JPEGImages/480p folder, the paper's
# setting) and folder (any folder of videos or image sequences). Nothing is downloaded.

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".gif")
# The 30 DAVIS 2017 validation videos (the Distracting Control Suite's "val" list); the other 60 are "train".
DAVIS17_VAL = (
    "bike-packing", "blackswan", "bmx-trees", "breakdance", "camel", "car-roundabout", "car-shadow", "cows",
    "dance-twirl", "dog", "dogs-jump", "drift-chicane", "drift-straight", "goat", "gold-fish", "horsejump-high",
    "india", "judo", "kite-surf", "lab-coat", "libby", "loading", "mbike-trick", "motocross-jump",
    "paragliding-launch", "parkour", "pigs", "scooter-black", "shooting", "soapbox",
)  # fmt: skip


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], exponent: float) -> np.ndarray:
    """A natural-looking texture: white noise shaped to a 1/f^exponent power spectrum, scaled to [0, 1]."""
    fy, fx = np.fft.fftfreq(shape[0])[:, None], np.fft.rfftfreq(shape[1])[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f**exponent
    spectrum[0, 0] = 0.0
    tex = np.fft.irfft2(spectrum, s=shape)
    return (tex - tex.min()) / (tex.max() - tex.min() + 1e-8)


def procedural_video(num_frames: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """One grayscale video: a drifting 1/f texture (camera pan with a slow zoom-like wobble) under 3-5 textured
    ellipses that move on their own smooth random paths, with slowly varying brightness. uint8 ``(T, size, size)``."""
    big = 2 * size
    ground = _smooth_noise(rng, (big * 2, big * 2), rng.uniform(1.2, 2.0))
    vel = rng.uniform(-1.5, 1.5, size=2) * size / 64
    start = rng.uniform(0, big, size=2)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    num_objects = int(rng.integers(3, 6))
    objects = []
    for _ in range(num_objects):
        ob = dict(tex=_smooth_noise(rng, (size, size), rng.uniform(0.8, 1.6)), pos=rng.uniform(0, size, 2))  # draws in order
        ob |= dict(vel=rng.normal(0, 1.0, 2) * size / 64, radii=rng.uniform(0.08, 0.22, 2) * size, angle=rng.uniform(0, np.pi))
        objects.append(dict(ob, spin=rng.normal(0, 0.05), gain=rng.uniform(0.4, 1.0)))
    phase = rng.uniform(0, 2 * np.pi, 2)
    frames = np.empty((num_frames, size, size), dtype=np.uint8)
    for t in range(num_frames):
        oy, ox = (start + vel * t + 6 * np.sin(0.03 * t + phase)) % big
        iy, ix = int(oy), int(ox)
        frame = ground[iy : iy + size, ix : ix + size].copy()
        for ob in objects:
            ob["vel"] = 0.95 * ob["vel"] + rng.normal(0, 0.25, 2) * size / 64  # a smooth random path
            ob["pos"] = (ob["pos"] + ob["vel"]) % size
            ob["angle"] += ob["spin"]
            dy, dx = yy - ob["pos"][0], xx - ob["pos"][1]
            dy, dx = (dy + size / 2) % size - size / 2, (dx + size / 2) % size - size / 2  # wrap around the edges
            c, s = np.cos(ob["angle"]), np.sin(ob["angle"])
            inside = ((c * dx + s * dy) / ob["radii"][1]) ** 2 + ((-s * dx + c * dy) / ob["radii"][0]) ** 2 <= 1
            frame[inside] = ob["gain"] * ob["tex"][inside]
        brightness = 0.75 + 0.25 * np.sin(0.02 * t + phase[1])
        frames[t] = np.clip(255 * brightness * frame, 0, 255).astype(np.uint8)
    return frames


def procedural_videos(num_videos=20, num_frames=500, size=64, seed=0, data_dir=None) -> list[np.ndarray]:
    """``num_videos`` procedural grayscale videos, deterministic given ``seed``, cached like the datasets."""

    def build() -> Episodes:
        rng = np.random.default_rng(seed)
        frames = np.stack([procedural_video(num_frames, size, rng) for _ in range(num_videos)])[:, :, None]
        return Episodes(frames, np.zeros((num_videos, num_frames - 1), np.int64), 0, 1)

    params = dict(num_videos=num_videos, num_frames=num_frames, size=size, seed=seed)
    data = cached("backgrounds-procedural", params, build, data_dir)
    return list(data.frames[:, :, 0])


def _to_gray(image: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def read_video(path: str | Path, size: int = 64, max_frames: int = 1000) -> np.ndarray:
    """A video file or a folder of image frames (sorted by name) as grayscale uint8 ``(T, size, size)``."""
    import cv2

    path = Path(path)
    frames = []
    if path.is_dir():
        for f in sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:max_frames]:
            image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if image is not None:
                frames.append(_to_gray(image, size))
    else:
        cap = cv2.VideoCapture(str(path))
        while len(frames) < max_frames:
            ok, image = cap.read()
            if not ok:
                break
            frames.append(_to_gray(image, size))
        cap.release()
    if not frames:
        raise ValueError(f"{path} holds no readable frames")
    return np.stack(frames)


def video_folder(path: str | Path, size: int = 64, max_frames: int = 1000, images_only: bool = False) -> dict:
    """Every video in ``path``: its sub-folders of images (DAVIS's layout) and, unless ``images_only``, its video
    files. Returns ``{name: (T, size, size) uint8}`` in sorted order. A missing or empty folder is a clear error."""
    path = Path(path)
    what = f"video files ({', '.join(VIDEO_SUFFIXES)}) or sub-folders of image frames"
    what = "sub-folders of JPEG frames (DAVIS 2017 JPEGImages/480p)" if images_only else what
    if not path.is_dir():
        raise FileNotFoundError(f"background directory {path} does not exist; it should hold {what}")
    has_images = lambda p: p.is_dir() and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir())
    entries = [p for p in sorted(path.iterdir()) if has_images(p)]
    if not images_only:
        entries += [p for p in sorted(path.iterdir()) if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES]
    if not entries:
        raise FileNotFoundError(f"background directory {path} holds no videos; it should hold {what}")
    videos = {}
    for p in sorted(entries):
        try:
            videos[p.stem if p.is_file() else p.name] = read_video(p, size, max_frames)
        except ValueError as err:
            print(f"skipping background video: {err}", file=sys.stderr)
    if not videos:
        raise FileNotFoundError(f"background directory {path}: none of its {len(entries)} videos could be read")
    return videos


def split_videos(videos: dict, eval_names: tuple = ()) -> tuple[list, list]:
    """Disjoint train and eval videos: those named in ``eval_names`` (e.g. DAVIS17_VAL) go to eval when any are
    present; otherwise the last quarter in sorted order (at least one). A single video serves both."""
    names = sorted(videos)
    held = [n for n in names if n in eval_names] if len(set(names) - set(eval_names)) else []
    if not held:
        held = names[len(names) - max(1, len(names) // 4) :] if len(names) >= 2 else []
    train = [videos[n] for n in names if n not in held]
    return train, ([videos[n] for n in held] if held else train)


def background_videos(source: str, directory=None, size=64, num_videos=20, num_frames=500, seed=0, data_dir=None):
    """(train videos, eval videos) for ``--background``: none, procedural, davis or folder."""
    if source == "none":
        return [], []
    if source == "procedural":
        videos = procedural_videos(num_videos, num_frames, size, seed, data_dir)
        return split_videos({f"{i:04d}": v for i, v in enumerate(videos)})
    if directory is None:
        raise FileNotFoundError(f"--background {source} needs --background-dir")
    if source == "davis":
        return split_videos(video_folder(directory, size, num_frames, images_only=True), DAVIS17_VAL)
    if source == "folder":
        return split_videos(video_folder(directory, size, num_frames))
    raise ValueError(f"unknown background source {source!r}; choose none, procedural, davis or folder")
