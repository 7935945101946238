"""Figures of a run's report, like the paper's: detections and landmarks, pose wireframes,
reprojection-error histograms, scores over the SA-LMPE rounds.

Image figures are drawn with OpenCV (BGR uint8 arrays, written as PNG); plots with
matplotlib's Agg backend (no display needed). Every writer is atomic.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxpose.data.tango import WIREFRAME_EDGES  # noqa: E402
from jaxpose.io import atomic_write  # noqa: E402

GREEN, RED, CYAN, YELLOW = (0, 220, 0), (0, 0, 255), (255, 255, 0), (0, 220, 255)
# The edges of the landmark model itself (antenna bases are not landmarks).
LANDMARK_EDGES = tuple((a, b) for a, b in WIREFRAME_EDGES if a < 11 and b < 11)


def _bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def _finite(p: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(p))) and bool(np.all(np.abs(p) < 1e6))


def draw_detection(
    image: np.ndarray,
    box_pred: np.ndarray,
    landmarks_pred: np.ndarray,
    box_gt: np.ndarray | None = None,
    landmarks_gt: np.ndarray | None = None,
) -> np.ndarray:
    """Predicted box (yellow) and landmarks (red), ground truth (cyan) when given."""
    out = _bgr(image)
    if box_gt is not None:
        cv2.rectangle(out, _pt(box_gt[:2]), _pt(box_gt[2:]), CYAN, 1)
    cv2.rectangle(out, _pt(box_pred[:2]), _pt(box_pred[2:]), YELLOW, 1)
    if landmarks_gt is not None:
        for p in landmarks_gt:
            if _finite(p):
                cv2.drawMarker(out, _pt(p), CYAN, cv2.MARKER_CROSS, 6, 1)
    for p in landmarks_pred:
        if _finite(p):
            cv2.circle(out, _pt(p), 2, RED, -1)
    return out


def draw_wireframe(image: np.ndarray, uv: np.ndarray, color=GREEN, edges=LANDMARK_EDGES) -> np.ndarray:
    """The landmark model projected with an estimated pose (``uv`` (11, 2)), as in the paper's
    qualitative figure: edges of the box and panel, dots at the antenna tips."""
    out = _bgr(image)
    for a, b in edges:
        if _finite(uv[a]) and _finite(uv[b]):
            cv2.line(out, _pt(uv[a]), _pt(uv[b]), color, 1, cv2.LINE_AA)
    for p in uv:
        if _finite(p):
            cv2.circle(out, _pt(p), 2, color, -1)
    return out


def montage(tiles: Sequence[np.ndarray], cols: int = 4) -> np.ndarray:
    """Tiles of equal size in a grid (blank tiles fill the last row)."""
    if not tiles:
        raise ValueError("montage of no images")
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // cols)
    grid = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        grid[r * h : (r + 1) * h, c * w : (c + 1) * w] = _bgr(tile)
    return grid


def write_png(path: str | Path, image: np.ndarray) -> Path:
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"{path}: OpenCV could not write the PNG")

    return atomic_write(path, write)


def _save(fig, path: str | Path) -> Path:
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


def error_histograms(errors: dict[str, np.ndarray], path: str | Path, max_px: float = 20.0) -> Path:
    """Overlaid histograms of per-landmark reprojection errors (pixels), one per pose."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(0.0, max_px, 41)
    for label, err in errors.items():
        err = np.asarray(err, dtype=np.float64).ravel()
        err = err[np.isfinite(err)]
        over = float(np.mean(err > max_px)) if err.size else 0.0
        ax.hist(np.clip(err, 0, max_px), bins=bins, alpha=0.55, label=f"{label} ({100 * over:.1f}% > {max_px:g} px)")
    ax.set_xlabel("reprojection error of the predicted landmarks (px)")
    ax.set_ylabel("landmarks")
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def scores_over_rounds(scores: dict[str, np.ndarray], path: str | Path, final: dict[str, float] | None = None) -> Path:
    """S_R, S_T and S (means over the images) after each SA-LMPE round; round 0 is the
    initial pose. ``final``: the same scores of the returned poses, drawn one step past the
    last round (they differ from it where a pose was moved into its depth range)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for label, values in scores.items():
        values = np.asarray(values, dtype=np.float64)
        line, = ax.plot(np.arange(len(values)), values, marker="o", label=label)
        if final is not None:
            ax.plot([len(values) - 1, len(values)], [values[-1], final[label]], ls=":", marker="*",
                    markevery=[1], ms=10, color=line.get_color())
    ax.set_xlabel("SA-LMPE round (0 = RANSAC initial pose" + (", last = returned poses)" if final else ")"))
    ax.set_ylabel("mean score")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def influence_bars(names: Sequence[str], series: dict[str, np.ndarray], path: str | Path, ylabel: str) -> Path:
    """Grouped bars, one group per landmark, one bar per series (e.g. rotation, translation)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    x = np.arange(len(names))
    width = 0.8 / max(len(series), 1)
    for k, (label, values) in enumerate(series.items()):
        ax.bar(x + (k - (len(series) - 1) / 2) * width, np.asarray(values, np.float64), width, label=label)
    ax.set_xticks(x, [str(n) for n in names], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def calibration_plot(pairs: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path) -> Path:
    """Actual against predicted error, log-log, one panel per quantity, with y = x."""
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 4), squeeze=False)
    for ax, (label, (predicted, actual)) in zip(axes[0], pairs.items()):
        p, a = np.asarray(predicted, np.float64), np.asarray(actual, np.float64)
        ok = np.isfinite(p) & np.isfinite(a) & (p > 0) & (a > 0)
        ax.scatter(p[ok], a[ok], s=8, alpha=0.6)
        if ok.any():
            lo, hi = min(p[ok].min(), a[ok].min()), max(p[ok].max(), a[ok].max())
            ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="actual = predicted")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.legend()
        ax.set_xlabel(f"predicted {label}")
        ax.set_ylabel(f"actual {label}")
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def loss_curves(curves: dict[str, np.ndarray], path: str | Path, ylabel: str) -> Path:
    """One line per run over its steps (log scale; non-finite points left out)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for label, values in curves.items():
        values = np.asarray(values, np.float64)
        ax.plot(np.arange(1, len(values) + 1), values, label=label)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)
