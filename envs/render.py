"""``rgb_array`` frames of a swarm env, drawn with numpy (no display needed)."""

from __future__ import annotations

import numpy as np

#: colours of clusters (``eval --gif-clusters``), distinct from the bodies' own
CLUSTER_COLOURS = np.array(
    [(230, 120, 0), (140, 60, 190), (0, 160, 170), (200, 40, 120), (110, 110, 20), (20, 20, 120), (150, 90, 40)],
    dtype=np.uint8,
)

COLOURS = {
    "background": (255, 255, 255),
    "range": (200, 200, 215),
    "agent": (40, 90, 200),
    "heading": (10, 10, 10),
    "prey": (215, 40, 40),
    "pool": (120, 200, 120),
    "obstacle": (90, 90, 90),
}


class Renderer:
    """Draws agents (with headings and visual ranges), prey, pools and obstacles.

    The view is centred on the agents' centroid and scaled to fit every body, with at least
    ``min_extent`` world units from the centre to the border.

    :param size: frame width and height in pixels
    :param min_extent: smallest half-width of the view, in world units
    """

    def __init__(self, size: int = 400, min_extent: float = 1.5) -> None:
        self.size, self.min_extent = size, min_extent
        self._figure = None
        yy, xx = np.mgrid[0:size, 0:size]
        self._xx, self._yy = xx, yy

    def frame(self, env) -> np.ndarray:
        img = np.empty((self.size, self.size, 3), dtype=np.uint8)
        img[:] = COLOURS["background"]
        bodies = np.concatenate([env.agent_positions, env.entity_positions])
        centre = env.agent_positions.mean(axis=0)
        extent = max(self.min_extent, 1.15 * np.abs(bodies - centre).max(initial=0.0) + 0.2)
        scale = self.size / (2 * extent)

        def to_px(p: np.ndarray) -> np.ndarray:
            return np.stack(
                [(p[..., 0] - centre[0]) * scale + self.size / 2, self.size / 2 - (p[..., 1] - centre[1]) * scale],
                axis=-1,
            )

        if np.isfinite(env.visual_range):
            for p in to_px(env.agent_positions):
                self._ring(img, p, env.visual_range * scale, COLOURS["range"])
        for node_type, p in zip(env.entity_types, to_px(env.entity_positions)):
            radius = getattr(env, "pool_radius", 0.05) * scale if node_type == "pool" else 6
            self._disc(img, p, max(radius, 3), COLOURS[node_type])
        heading_ends = to_px(env.agent_positions + 0.12 * env.agent_headings * extent / self.min_extent)
        colours = getattr(env, "agent_colours", None)
        if colours is None:
            colours = [COLOURS["agent"]] * len(env.agent_positions)
        for p, q, colour in zip(to_px(env.agent_positions), heading_ends, colours):
            self._disc(img, p, 5, tuple(int(c) for c in colour))
            self._line(img, p, q, COLOURS["heading"])
        return img

    def _disc(self, img: np.ndarray, c: np.ndarray, r: float, colour) -> None:
        img[(self._xx - c[0]) ** 2 + (self._yy - c[1]) ** 2 <= r * r] = colour

    def _ring(self, img: np.ndarray, c: np.ndarray, r: float, colour) -> None:
        d = np.sqrt((self._xx - c[0]) ** 2 + (self._yy - c[1]) ** 2)
        img[np.abs(d - r) <= 0.8] = colour

    def _line(self, img: np.ndarray, p: np.ndarray, q: np.ndarray, colour) -> None:
        t = np.linspace(0.0, 1.0, 32)[:, None]
        pts = np.round(p + t * (q - p)).astype(int)
        ok = (pts >= 0).all(axis=1) & (pts < self.size).all(axis=1)
        img[pts[ok, 1], pts[ok, 0]] = colour

    def show(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if self._figure is None:
            self._figure = plt.figure("sb3-hepn")
            self._image = plt.imshow(frame)
            plt.axis("off")
        else:
            self._image.set_data(frame)
        plt.pause(0.001)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
