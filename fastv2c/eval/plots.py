"""Figures of the evaluation (matplotlib, Agg back end, written straight to PNG files).

* :func:`plot_per_joint_error`: mean error per joint, a bar chart (the paper's Fig. 4);
* :func:`plot_success_curve` / :func:`plot_success_curves`: fraction of frames with max joint error below D (Fig. 5);
* :func:`plot_skeleton`: the 21-joint skeleton projected over the depth image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastv2c import checks as check
from fastv2c.files import atomic_write
from fastv2c.eval.metrics import JOINT_NAMES
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

#: Bones as (parent, child) joint indices in MSRA order: wrist to each finger's base, then along it.
SKELETON_EDGES = tuple((0, 1 + 4 * f) for f in range(5)) + tuple(
    (1 + 4 * f + k, 2 + 4 * f + k) for f in range(5) for k in range(3))

_FINGER_COLOURS = ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg", force=True)  # headless: never open a window, never need a display
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path) -> Path:
    """Write the figure atomically (temp + rename), so a killed run leaves no half PNG."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))


def plot_per_joint_error(per_joint_mm, path, names=None, title: str = "Mean error per joint") -> Path:
    """Bar chart of ``(J,)`` per-joint mean errors (mm) to the PNG ``path``; returns the path."""
    err = check.as_array("per_joint_mm", per_joint_mm, dtype=np.float64, ndim=1)
    check.check_finite("per_joint_mm", err)
    if names is None:
        names = JOINT_NAMES if err.size == len(JOINT_NAMES) else [f"joint{j}" for j in range(err.size)]
    if len(names) != err.size:
        raise ValueError(f"names must have one entry per joint ({err.size}), got {len(names)}")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.bar(np.arange(err.size), err, color="tab:blue")
    ax.set_xticks(np.arange(err.size))
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("mean error (mm)")
    ax.axhline(float(err.mean()), color="tab:red", lw=1, ls="--", label=f"mean {err.mean():.1f} mm")
    ax.legend(loc="upper left")
    ax.set_title(title)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def plot_success_curve(thresholds_mm, fraction, path, title: str = "Success frames", label: str | None = None) -> Path:
    """Fraction of frames (0..1) whose maximum joint error is below D, against D in mm, to PNG."""
    return plot_success_curves([(label, thresholds_mm, fraction)], path, title, figsize=(5, 4))


def plot_success_curves(curves, path, title: str = "Success frames", figsize=(6, 4.5)) -> Path:
    """Success-frame curves ``(label, thresholds_mm, fraction)`` of one or more networks in one PNG
    (a legend when any curve has a label); ``fraction`` in 0..1 per threshold."""
    checked = []
    for label, thresholds_mm, fraction in curves:
        d = check.as_array("thresholds_mm", thresholds_mm, dtype=np.float64, ndim=1)
        f = check.as_array("fraction", fraction, dtype=np.float64, ndim=1)
        if d.shape != f.shape:
            raise ValueError(f"thresholds_mm and fraction must have the same shape, got {d.shape} and {f.shape}")
        check.check_finite("thresholds_mm", d)
        check.check_finite("fraction", f)
        checked.append((label, d, f))
    if not checked:
        raise ValueError("plot_success_curves needs at least one curve")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=figsize)
    for label, d, f in checked:
        ax.plot(d, f * 100.0, lw=2, label=label)
    ax.set_xlabel("maximum allowed distance to ground truth D (mm)")
    ax.set_ylabel("fraction of frames with all joints within D (%)")
    ax.set_xlim(min(float(d.min()) for _, d, _ in checked), max(float(d.max()) for _, d, _ in checked))
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    if any(label for label, _, _ in checked):
        ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def project_joints(joints_mm, intrinsics: Intrinsics = MSRA_INTRINSICS) -> np.ndarray:
    """``(J, 3)`` world joints (mm) -> ``(J, 2)`` pixel ``(u, v)`` with the pinhole intrinsics."""
    j = check.as_array("joints_mm", joints_mm, dtype=np.float64, shape=(None, 3))
    check.check_finite("joints_mm", j)
    if np.any(j[:, 2] <= 0):
        raise ValueError("joints_mm must lie in front of the camera (z > 0) to be projected")
    u = j[:, 0] * intrinsics.fx / j[:, 2] + intrinsics.cx
    v = intrinsics.cy - j[:, 1] * intrinsics.fy / j[:, 2]
    return np.stack([u, v], axis=1)


def plot_skeleton(depth, joints_mm, path, box=None, gt_mm=None, intrinsics: Intrinsics = MSRA_INTRINSICS,
                  title: str | None = None) -> Path:
    """Draw the 21-joint skeleton over a depth image and write a PNG.

    ``depth`` is a full ``(H, W)`` image, or an MSRA crop with its ``box = (left, top, right, bottom)``
    (drawn at its place in image coordinates). ``joints_mm`` (and optional ground truth ``gt_mm``,
    dashed) are ``(21, 3)`` world mm, projected with ``intrinsics``.
    """
    img = check.as_array("depth", depth, dtype=np.float32, ndim=2)
    uv = project_joints(joints_mm, intrinsics)
    if uv.shape[0] != len(JOINT_NAMES):
        raise ValueError(f"joints_mm must have shape ({len(JOINT_NAMES)}, 3), got {np.shape(joints_mm)}")
    if box is None:
        left, top = 0, 0
    else:
        left, top, right, bottom = (int(x) for x in check.check_boxes(np.asarray(box).reshape(1, 4), 1, intrinsics)[0])
        if img.shape != (bottom - top, right - left):
            raise ValueError(f"depth must have shape {(bottom - top, right - left)} for box {tuple(box)}, got {img.shape}")
    shown = np.where(img > 0, img, np.nan)  # no-data pixels stay blank instead of darkest
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5 * img.shape[0] / max(img.shape[1], 1) + 0.5))
    extent = (left - 0.5, left + img.shape[1] - 0.5, top + img.shape[0] - 0.5, top - 0.5)
    ax.imshow(shown, cmap="gray_r", extent=extent, interpolation="nearest")

    def draw(points, style, alpha):
        for parent, child in SKELETON_EDGES:
            colour = _FINGER_COLOURS[(child - 1) // 4]
            ax.plot(points[[parent, child], 0], points[[parent, child], 1], style, color=colour, lw=2, alpha=alpha)
        ax.scatter(points[:, 0], points[:, 1], s=12, c="black", zorder=3, alpha=alpha)

    if gt_mm is not None:
        draw(project_joints(gt_mm, intrinsics), "--", 0.5)
    draw(uv, "-", 1.0)
    # Keep the whole skeleton in view even where it leaves the crop.
    ax.set_xlim(min(extent[0], uv[:, 0].min() - 5), max(extent[1], uv[:, 0].max() + 5))
    ax.set_ylim(max(extent[2], uv[:, 1].max() + 5), min(extent[3], uv[:, 1].min() - 5))
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    if title:
        ax.set_title(title)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)
