"""Bird's-eye pictures of ground-truth frames, side by side (PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gtrefine.io.atomic import atomic_save_figure


def densest_structure(
    points: np.ndarray, size: float, min_height: float = 0.5
) -> tuple[float, float]:
    """Centre of the ``size`` x ``size`` m square holding the most points above the ground:
    where doubled walls and smeared objects show best."""
    tall = points[points[:, 2] > points[:, 2].min() + min_height + 1.0] if len(points) else points
    if len(tall) == 0:
        return 0.0, 0.0
    cells = np.floor(tall[:, :2] / size).astype(np.int64)
    keys, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    members = tall[inverse.reshape(-1) == np.argmax(counts), :2]
    return float(members[:, 0].mean()), float(members[:, 1].mean())


def render_bev(
    clouds: list[tuple[str, np.ndarray]], path: str | Path, title: str = "", zoom: float = 8.0
) -> Path:
    """Writes one column per cloud: the whole frame from above, and a zoom on its densest structure.

    Points are drawn by height (colour) in the anchor's LiDAR frame, x forward, y left.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    everything = np.concatenate([points for _, points in clouds]) if clouds else np.zeros((0, 3))
    low, high = np.percentile(everything[:, 2], [2, 98]) if len(everything) else (0.0, 1.0)
    centre = densest_structure(clouds[0][1], zoom) if clouds else (0.0, 0.0)
    figure, axes = plt.subplots(2, len(clouds), figsize=(5.2 * len(clouds), 10.4), squeeze=False)
    for column, (name, points) in enumerate(clouds):
        for row, half in enumerate((None, zoom / 2)):
            axis = axes[row][column]
            if half is None:
                shown = points
                axis.set_title(f"{name}: {len(points):,} points")
            else:
                inside = (np.abs(points[:, 0] - centre[0]) < half) & (
                    np.abs(points[:, 1] - centre[1]) < half
                )
                shown = points[inside]
                axis.set_xlim(centre[1] + half, centre[1] - half)
                axis.set_ylim(centre[0] - half, centre[0] + half)
                axis.set_title(f"{name}: zoom {zoom:g} m around ({centre[0]:.0f}, {centre[1]:.0f})")
            order = np.argsort(shown[:, 2])
            axis.scatter(
                shown[order, 1],
                shown[order, 0],
                c=shown[order, 2],
                s=0.3 if half is None else 1.5,
                cmap="viridis",
                vmin=low,
                vmax=high,
                linewidths=0,
            )
            axis.set_aspect("equal")
            if half is None:
                axis.invert_xaxis()
            axis.set_xlabel("y (m, left)")
            axis.set_ylabel("x (m, forward)")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return atomic_save_figure(figure, path)
