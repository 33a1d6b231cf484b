"""Rollout GIFs: every frame carries the step counter, the team return so far and a legend."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageSequence

from envs.render import COLOURS
from sb3_hepn.common.evaluation import annotate_frame, evaluate


class _Still:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros((len(obs), 2), np.float32), None


def _band_has(band: np.ndarray, colour: tuple[int, int, int]) -> bool:
    return bool((np.abs(band.astype(int) - colour).sum(-1) < 30).any())


def test_gif_frames_show_step_return_and_legend(tmp_path) -> None:
    path = tmp_path / "rollout.gif"
    summary = evaluate(_Still(), "pursuit", dict(n_agents=3, max_cycles=6), episodes=1, gif=path)
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(path))]
    assert summary["gif"] == str(path) and len(frames) == 6
    assert all(f.shape == (440, 400, 3) for f in frames)  # the 400 px frame and a 40 px band
    bands = [f[400:] for f in frames]
    assert all(_band_has(b, COLOURS["agent"]) and _band_has(b, COLOURS["prey"]) for b in bands)
    assert not any(_band_has(b, COLOURS["pool"]) for b in bands)  # no pools in Pursuit: not in the legend
    assert not np.array_equal(bands[0][:20], bands[-1][:20])  # the counter and the return change


def test_annotated_text_depends_on_the_numbers() -> None:
    frame = np.full((100, 120, 3), 255, np.uint8)
    a, b = annotate_frame(frame, 3, -1.0, ("agent",)), annotate_frame(frame, 4, -1.0, ("agent",))
    c = annotate_frame(frame, 3, -250.0, ("agent",))
    assert a.shape == (140, 120, 3) and np.array_equal(a[:100], frame)
    assert not np.array_equal(a, b) and not np.array_equal(a, c)
