"""Tests of the rollout plots: files are written, and matplotlib's global state is left alone.

The rollout has the configuration and array shapes of tests/test_closed_loop.py
(two command knots, one push slot, 3 s trot), so in one session both modules
share one compiled closed loop.
"""

import matplotlib
import numpy as np
import pytest
from PIL import Image

from jaxmpc._experiments import simulate
from jaxmpc._scenario import LoopConfig, make_pushes, ramp_commands, standing_start
from jaxmpc._plots import animate_rollout, plot_footfalls, plot_states

CONFIG = LoopConfig(duration=3.0)


@pytest.fixture(scope="module")
def rollout():
    # A push at 1 s so the plots show a recovery.
    sc = standing_start("trot", 0.5, pushes=make_pushes([1.0], [[-10.0, 5.0, 0.0]]),
                        commands=ramp_commands([1.0, 2.0], [0.5, 0.5]))
    return simulate(sc, CONFIG)


def _png_size(path):
    with Image.open(path) as im:
        return im.format, im.size


def test_state_plot(rollout, tmp_path):
    backend, rc = matplotlib.get_backend(), dict(matplotlib.rcParams)
    path = plot_states(rollout, tmp_path / "states.png", title="trot 0.5 m/s")
    fmt, size = _png_size(path)
    assert fmt == "PNG" and size[0] > 500 and size[1] > 400
    assert matplotlib.get_backend() == backend
    assert dict(matplotlib.rcParams) == rc


def test_footfall_plot(rollout, tmp_path):
    path = plot_footfalls({"trot": rollout, "trot again": rollout}, tmp_path / "footfalls.png")
    fmt, size = _png_size(path)
    assert fmt == "PNG" and size[0] > size[1]  # two panels side by side


def test_gif(rollout, tmp_path):
    path = animate_rollout(rollout, tmp_path / "trot.gif", stride=8, dpi=30, fps=10)
    with open(path, "rb") as f:
        assert f.read(6) in (b"GIF87a", b"GIF89a")
    with Image.open(path) as im:
        assert im.n_frames == 12 * 4 // 8


def test_gif_frames_move_below_the_title(rollout, tmp_path):
    """Drawn over a fixed background, the frames still change below the title (the body and the
    legs move), and no two consecutive frames are the same picture."""
    path = animate_rollout(rollout, tmp_path / "trot.gif", stride=2, dpi=30, fps=10)
    frames = []
    with Image.open(path) as im:
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), int))
    top = frames[0].shape[0] // 6  # the title band
    assert len(frames) == 24 and all(np.any(a[top:] != b[top:]) for a, b in zip(frames, frames[1:]))


def test_plot_errors(rollout, tmp_path):
    summary_only = rollout._replace(log=None)
    with pytest.raises(ValueError, match="log='full'"):
        plot_states(summary_only, tmp_path / "x.png")
    with pytest.raises(ValueError, match="index"):
        plot_states(rollout, tmp_path / "x.png", index=0)
    with pytest.raises(ValueError, match="stride"):
        animate_rollout(rollout, tmp_path / "x.gif", stride=0)
    with pytest.raises(ValueError, match="labels"):
        plot_footfalls([rollout], tmp_path / "x.png", labels=["a", "b"])
    assert not list(tmp_path.iterdir())
    assert np.asarray(rollout.log.time).shape == (12,)


def test_footfall_plot_of_a_batch(rollout, tmp_path):
    """A batched Rollout (itself a tuple) gives one panel per member."""
    import jax

    batch = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * 3),
                                   rollout._replace(wall_seconds=None, solve_seconds=None))
    path = plot_footfalls(batch, tmp_path / "batch.png", labels=["a", "b", "c"])
    fmt, size = _png_size(path)
    assert fmt == "PNG" and size[0] > 2.5 * size[1]  # three panels side by side
