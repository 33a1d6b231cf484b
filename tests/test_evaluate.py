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


def test_a_gif_coloured_by_cluster_shows_the_team_assignment(tmp_path) -> None:
    from envs import make_parallel_env
    from envs.render import CLUSTER_COLOURS, Renderer
    from sb3_hepn import HEPNPPO, make_vec_env

    # the renderer draws each agent in its own colour
    env = make_parallel_env("rendezvous", n_agents=3, render_mode="rgb_array")
    env.reset(seed=0)
    env.agent_colours = CLUSTER_COLOURS[[0, 1, 2]]
    frame = Renderer().frame(env)
    for colour in CLUSTER_COLOURS[:3]:
        assert (frame == colour).all(-1).sum() > 20
    # evaluate colours the agents by the policy's team clusters
    venv = make_vec_env("pursuit", 1, dict(n_agents=3, max_cycles=8), seed=0)
    model = HEPNPPO(
        "HEPNPolicy",
        venv,
        n_steps=8,
        seed=0,
        policy_kwargs=dict(layout=venv.layout, hidden_dim=8, message_dim=4, n_clusters=2),
    )
    path = tmp_path / "clusters.gif"
    evaluate(model, "pursuit", dict(n_agents=3, max_cycles=8), episodes=1, gif=path, gif_clusters=True, normalise=False)
    first = np.asarray(next(ImageSequence.Iterator(Image.open(path))).convert("RGB")).reshape(-1, 3).astype(int)
    used = [c for c in CLUSTER_COLOURS[:2] if (np.abs(first - c).max(-1) <= 12).sum() > 20]
    assert used, "no agent drawn in a cluster colour"
    plain = tmp_path / "plain.gif"
    evaluate(model, "pursuit", dict(n_agents=3, max_cycles=8), episodes=1, gif=plain, normalise=False)
    second = np.asarray(next(ImageSequence.Iterator(Image.open(plain))).convert("RGB")).reshape(-1, 3).astype(int)
    assert not any((np.abs(second - c).max(-1) <= 12).sum() > 20 for c in CLUSTER_COLOURS[:2])
