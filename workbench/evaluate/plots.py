"""Figures of the retrieval evaluation: PR curves per space (every method) and t-SNE of the token spaces."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from workbench.fileio import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pr(curves: dict[str, dict], space: str, chance: float, path: str | os.PathLike) -> Path:
    """One PR curve per method (``{"precision", "recall", "ap"}``) with the chance line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, c in curves.items():
        if c["recall"]:
            ax.plot(c["recall"], c["precision"], label=f"{name} (AP {c['ap']:.3f})", lw=1.4)
    ax.axhline(chance, color="grey", ls="--", lw=1, label=f"chance ({chance:.3f})")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=f"{space.upper()} space")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)


def tsne_2d(x: np.ndarray, seed: int = 0) -> np.ndarray:
    """PCA to 50 dimensions, then t-SNE to 2 (fixed seed)."""
    from sklearn.decomposition import PCA
    from sklearn.manifold import TSNE

    n = len(x)
    if n < 5:
        return np.zeros((n, 2))
    x = PCA(n_components=min(50, x.shape[1], n), random_state=seed).fit_transform(x)
    return TSNE(n_components=2, perplexity=float(min(30, max(2, n // 4))), init="pca",
                random_state=seed).fit_transform(x)


def plot_tsne(g_act: np.ndarray, steer: np.ndarray, g_acc: np.ndarray, brake: np.ndarray, title: str,
              path: str | os.PathLike, seed: int = 0) -> Path:
    """Two panels: t-SNE of g_act coloured by steer, of g_acc coloured by brake state."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    a = tsne_2d(g_act, seed)
    sc = axes[0].scatter(a[:, 0], a[:, 1], c=steer, cmap="coolwarm", vmin=-0.3, vmax=0.3, s=6)
    fig.colorbar(sc, ax=axes[0], label="steer (clipped to ±0.3)")
    axes[0].set_title(f"{title}: g_act by steer")
    b = tsne_2d(g_acc, seed)
    brake = np.asarray(brake, bool)
    axes[1].scatter(b[~brake, 0], b[~brake, 1], s=6, c="tab:blue", label="no brake")
    axes[1].scatter(b[brake, 0], b[brake, 1], s=6, c="tab:red", label="brake")
    axes[1].legend(fontsize=8)
    axes[1].set_title(f"{title}: g_acc by brake")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return Path(path)
