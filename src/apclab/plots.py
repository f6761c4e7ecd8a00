"""Figures shared by the demo and the experiments (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from apclab.analysis import pca_2d  # noqa: E402


def scatter_by_label(s2: np.ndarray, labels: np.ndarray, names: list[str], path: Path, title: str) -> None:
    """2-D PCA of s2, one colour per context, legend with context names."""
    xy, pca = pca_2d(s2)
    fig, ax = plt.subplots(figsize=(6, 5))
    for i, name in enumerate(names):
        m = labels == i
        if m.any():
            ax.scatter(xy[m, 0], xy[m, 1], s=8, alpha=0.6, label=name)
    ev = pca.explained_variance_ratio_
    ax.set_xlabel(f"PC 1 ({ev[0]:.0%} of variance)")
    ax.set_ylabel(f"PC 2 ({ev[1]:.0%} of variance)")
    ax.set_title(title, fontsize=10)
    ax.legend(markerscale=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
