"""What a depth file's path says about its frame, for the titles and ground truth of skeleton plots.

* :func:`describe_depth_file`: subject (or group), gesture (or sequence) and frame number, read
  from the data set's own file layout: MSRA ``P3/5/000012_depth.bin``; NYU
  ``test/depth_1_0000013.png``; ICVL ``Depth/test_seq_1/image_0012.png``; HANDS2017
  ``images/image_D00000013.png``. Parts a path does not show stay None.
* :func:`truth_beside`: the ground truth of an MSRA ``*_depth.bin`` frame from the ``joint.txt``
  of its gesture folder, when there is one (the other data sets keep their labels in large files
  elsewhere in the tree, which a plot does not read).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fastv2c.datasets import JOINT_FILE, SUBJECTS, DatasetInfo, get_dataset, layouts, read_joint_txt

_MSRA_BIN = re.compile(r"^([0-9]+)_depth\.bin$")
_NYU_PNG = re.compile(r"^depth_[0-9]+_([0-9]+)\.png$")
_ICVL_PNG = re.compile(r"^image_([0-9]+)\.png$")
_HANDS2017_PNG = re.compile(r"^image_D([0-9]+)\.png$")


@dataclass(frozen=True)
class FrameLabel:
    """Where a frame sits in its data set: ``subject`` (MSRA's ``P3``, or a group such as ``test``),
    ``gesture`` (MSRA's gesture, or a sequence name) and ``frame`` (its number there); None where unknown."""

    subject: str | None = None
    gesture: str | None = None
    frame: int | None = None


def _msra_label(path: Path) -> FrameLabel:
    m = _MSRA_BIN.match(path.name)
    if not m:
        return FrameLabel()
    subject = path.parent.parent.name if path.parent.parent.name in SUBJECTS else None
    return FrameLabel(subject, path.parent.name if subject else None, int(m.group(1)))


def _nyu_label(path: Path) -> FrameLabel:
    m = _NYU_PNG.match(path.name)
    if not m:
        return FrameLabel()
    group = path.parent.name if path.parent.name in layouts.NYU_GROUP_FOLDERS else None
    return FrameLabel(group, None, int(m.group(1)) - 1)  # the store counts NYU's frames from 0


def _icvl_label(path: Path) -> FrameLabel:
    m = _ICVL_PNG.match(path.name)
    if not m:
        return FrameLabel()
    sequence = path.parent.name if path.parent.parent.name == "Depth" else None
    group = None if sequence is None else ("test" if sequence in layouts.ICVL_TEST_SEQUENCES else "train")
    return FrameLabel(group, sequence, int(m.group(1)))


def _hands2017_label(path: Path) -> FrameLabel:
    m = _HANDS2017_PNG.match(path.name)
    return FrameLabel(frame=int(m.group(1)) - 1) if m else FrameLabel()


_READERS = {"msra": _msra_label, "nyu": _nyu_label, "icvl": _icvl_label, "hands2017": _hands2017_label}


def describe_depth_file(path, dataset: DatasetInfo | str) -> FrameLabel:
    """The :class:`FrameLabel` that ``path``'s place in ``dataset``'s layout gives (empty when it
    follows no layout of that data set: a ``.npy`` image, a renamed file)."""
    info = get_dataset(dataset)
    return _READERS.get(info.name, lambda _: FrameLabel())(Path(path))


def truth_beside(path, dataset: DatasetInfo | str) -> np.ndarray | None:
    """Ground truth ``(J, 3)`` mm of the frame in ``path``, or None when none lies beside it.

    Only MSRA keeps its labels beside the frames: row ``frame`` of the gesture folder's
    ``joint.txt``. A ``joint.txt`` that cannot be read, or lists fewer frames, gives None with a
    warning naming it (the plot is then drawn without the truth).
    """
    info = get_dataset(dataset)
    path = Path(path)
    label = describe_depth_file(path, info)
    labels = path.parent / JOINT_FILE
    if info.name != "msra" or label.frame is None or not labels.is_file():
        return None
    try:
        joints = read_joint_txt(labels)
    except (OSError, ValueError) as exc:
        warnings.warn(f"{labels}: not used as the ground truth of {path.name}: {exc}", stacklevel=2)
        return None
    if label.frame >= joints.shape[0]:
        warnings.warn(f"{labels} lists {joints.shape[0]} frames, not frame {label.frame} ({path.name}); "
                      "its ground truth is not drawn", stacklevel=2)
        return None
    return joints[label.frame].astype(np.float64)


def plot_depth_file(path, crop, box, joints_mm, png, dataset: DatasetInfo | str, intrinsics, note: str = "") -> dict:
    """The skeleton plot of one predicted depth file: titled with its subject, gesture and frame
    (:func:`describe_depth_file`), its ground truth overlaid when :func:`truth_beside` finds it.

    ``crop``/``box``: the frame's depth crop and box; ``joints_mm`` the prediction ``(J, 3)``;
    ``note``: a last title line (e.g. the reference source). Returns ``{"plot": png,
    "ground_truth": the joint.txt drawn, or None}``.
    """
    from fastv2c.eval import metrics, plots

    info = get_dataset(dataset)
    path = Path(path)
    label = describe_depth_file(path, info)
    truth = truth_beside(path, info)
    lines = [path.name] + ([note] if note else [])
    if truth is not None:
        lines.append(f"max joint error {float(metrics.max_joint_error(joints_mm, truth)[0]):.1f} mm")
    title = plots.frame_title(info, subject=label.subject, gesture=label.gesture, frame=label.frame,
                              note=", ".join(lines))
    plots.plot_skeleton(crop, joints_mm, png, box=box, gt_mm=truth, intrinsics=intrinsics, title=title,
                        edges=info.edges, joint_names=info.joint_names)
    return {"plot": str(png), "ground_truth": None if truth is None else str(path.parent / JOINT_FILE)}


__all__ = ["FrameLabel", "describe_depth_file", "truth_beside", "plot_depth_file"]
