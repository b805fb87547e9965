"""The two figures: the Grad-CAM grid (rows = scenes; columns = original, then each encoder) and the t-SNE
panels (one per encoder, before / after in shared colours)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

BEFORE_COLOR, AFTER_COLOR = "#1f77b4", "#ff7f0e"


def _pyplot():  # noqa: ANN202 -- matplotlib's module
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def overlay(image: np.ndarray, cam: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """uint8 (H, W, 3) image with a [0, 1] (H, W) map blended on top (the `grad-cam` package's colouring)."""
    from pytorch_grad_cam.utils.image import show_cam_on_image

    return show_cam_on_image(
        image.astype(np.float32) / 255.0, cam.astype(np.float32), use_rgb=True, image_weight=1 - alpha
    )


def gradcam_grid(
    path: Path,
    images: list[np.ndarray],
    boxes: list[list[tuple[float, float, float, float]] | None],
    row_titles: list[str],
    columns: dict[str, list[np.ndarray]],
    column_notes: dict[str, str],
    title: str,
    caption: str,
) -> Path:
    """Rows = scenes; first column the original frame (interaction boxes dashed), then one column per encoder
    with its map (already on the original frame's pixels) blended over the frame."""
    from matplotlib.patches import Rectangle

    plt = _pyplot()
    n_rows, n_cols = len(images), 1 + len(columns)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(2.6 * n_cols, 2.6 * n_rows + 0.9), squeeze=False)
    for r, image in enumerate(images):
        ax = axes[r, 0]
        ax.imshow(image)
        for x, y, w, h in boxes[r] or []:
            ax.add_patch(Rectangle((x, y), w, h, fill=False, edgecolor="lime", linestyle="--", linewidth=1.2))
        ax.set_ylabel(row_titles[r], fontsize=7)
        for c, cams in enumerate(columns.values(), start=1):
            axes[r, c].imshow(overlay(image, cams[r]))
    axes[0, 0].set_title("original (boxes: gripper, object)", fontsize=8)
    for c, label in enumerate(columns, start=1):
        note = column_notes.get(label, "")
        axes[0, c].set_title(f"{label}\n{note}" if note else label, fontsize=8)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.text(0.5, 0.005, caption, ha="center", va="bottom", fontsize=7, wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tsne_panels(
    path: Path, points: dict[str, np.ndarray], after: np.ndarray, title: str, notes: dict[str, str]
) -> Path:
    """One panel per encoder of its (N, 2) t-SNE points, coloured before / after the state change."""
    plt = _pyplot()
    n = len(points)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    for ax, (label, xy) in zip(axes[0], points.items(), strict=True):
        ax.scatter(*xy[~after].T, s=10, c=BEFORE_COLOR, alpha=0.75, label="before the state change")
        ax.scatter(*xy[after].T, s=10, c=AFTER_COLOR, alpha=0.75, label="after the state change")
        ax.set_title(f"{label}\n{notes.get(label, '')}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
