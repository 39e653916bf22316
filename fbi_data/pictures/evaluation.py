"""The picture of ``fbi-learn eval`` for Flow2Tactile: predicted vs ground-truth contact per window on one map.

Every panel is the same per-link tactile map (``fbi_data.pictures.tactile_map``) of the store's layout, so
panels compare at a glance; each keypoint is coloured by the outcome of the prediction thresholded at the
run's threshold: hit (both in contact), missed (contact the prediction did not see), false alarm, and grey
for no contact in either. The windows shown are fixed by rule: evenly spaced through the more-touching half
of the held-out windows, ordered by ground-truth contact count.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fbi_data.pictures.tactile_map import NO_CONTACT, draw_tactile_map, store_map

HIT = (0.55, 0.10, 0.75)
MISSED = (0.90, 0.15, 0.15)
FALSE_ALARM = (0.20, 0.60, 0.95)
FIGSIZE = (16.0, 10.0)  # inches, 1600 x 1000 at dpi 100


def pick_windows(gt: np.ndarray, count: int) -> list[int]:
    """``count`` window indices evenly spaced through the half of ``gt (N, K)`` with most contacts."""
    order = np.argsort(-gt.sum(1), kind="stable")
    return [int(order[i]) for i in np.linspace(0, max(len(order) // 2, 1) - 1, min(count, len(order))).astype(int)]


def draw_contact_windows(path: str | Path, attrs: dict, gt: np.ndarray, predicted: np.ndarray, title: str,
                         rows: int = 2, cols: int = 3) -> Path:
    """Write the picture of ``rows x cols`` windows: gt, predicted (N, K) bool; attrs: the store's root
    attributes (they name the layout of the map)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    gt, predicted = np.asarray(gt, bool), np.asarray(predicted, bool)
    tmap = store_map(attrs, gt.shape[1])
    fig, axes = plt.subplots(rows, cols, figsize=FIGSIZE, dpi=100, squeeze=False)
    windows = pick_windows(gt, rows * cols)
    for ax, w in zip(axes.ravel(), windows):
        g, p = gt[w], predicted[w]
        colors = np.tile(np.asarray(NO_CONTACT), (len(g), 1))
        colors[g & p], colors[g & ~p], colors[~g & p] = HIT, MISSED, FALSE_ALARM
        draw_tactile_map(ax, tmap, colors, labels=True)
        tp = int((g & p).sum())
        f1 = 2 * tp / max(int(g.sum()) + int(p.sum()), 1)
        ax.set_title(f"window {w}: {int(g.sum())} in contact, {int(p.sum())} predicted, F1 {f1:.2f}", fontsize=10)
    for ax in axes.ravel()[len(windows):]:
        ax.set_axis_off()
    legend = [Patch(color=HIT, label="hit (contact, predicted)"), Patch(color=MISSED, label="missed (contact, not predicted)"),
              Patch(color=FALSE_ALARM, label="false alarm (predicted, no contact)"), Patch(color=NO_CONTACT, label="no contact")]
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=10, frameon=False)
    fig.suptitle(title, fontsize=12)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.92, bottom=0.06, wspace=0.05, hspace=0.12)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
