"""Reading NYU, ICVL and HANDS2017 trees: full depth frames, cut down to the hand, as ragged batches.

:func:`parts` splits a tree into :class:`Part` s (a run of up to :data:`PART_FRAMES` frames of one
sequence: the unit of work of a ``fastv2c preprocess`` worker), having read and checked the label
files once; :func:`read_part` reads a part's PNGs and cuts each frame down to the hand with the
data set's segmentation (:attr:`fastv2c.datasets.DatasetInfo.segmentation`), one frame at a time, so
a worker holds one full frame at a time and a part's crops. The result is a
:class:`fastv2c.datasets.SequenceData`, the same as an MSRA sequence gives, so the store is built
the same way for every data set.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fastv2c.datasets.descriptors import DatasetInfo, get_dataset
from fastv2c.datasets import layouts
from fastv2c.datasets.depth_png import read_depth_png
from fastv2c.datasets.types import BadFrameError, SequenceData, Skipped, skippable
from fastv2c.errors import Hint, with_hints

log = logging.getLogger(__name__)

#: Frames per part: the crops of one part stay in a worker's memory until its chunk is written, and
#: small parts keep every core busy to the end (HANDS2017: 3,829 parts).
PART_FRAMES = 250
#: The PNG encoding of each data set's depth images.
ENCODING = {"nyu": "nyu", "icvl": "gray16", "hands2017": "gray16"}


@dataclass(frozen=True)
class Part:
    """Frames ``files`` of sequence ``gesture`` in group ``subject`` (0 train, 1 test or held out).

    ``joints`` ``(n, J, 3)`` mm (fastv2c's frame), ``first_frame`` the position of the first one in
    its group's label list (the store's ``frame``, so centre files map onto frames), ``chunk`` the
    part's unique name, ``path`` the tree (for messages).
    """

    dataset: str
    subject: int
    gesture: int
    chunk: str
    path: Path
    files: tuple[str, ...]
    joints: np.ndarray = field(repr=False, compare=False)
    first_frame: int = 0

    @property
    def name(self) -> str:
        return self.chunk

    @property
    def count(self) -> int:
        return len(self.files)


def _chunks(dataset: str, group: int, gesture: int, tag: str, root: Path, files: list[str], joints: np.ndarray,
            first: int = 0) -> list[Part]:
    out = []
    for start in range(0, len(files), PART_FRAMES):
        stop = min(start + PART_FRAMES, len(files))
        out.append(Part(dataset, group, gesture, f"{group}_{tag}_{start // PART_FRAMES:04d}", root,
                        tuple(files[start:stop]), np.ascontiguousarray(joints[start:stop], np.float32),
                        first + start))
    return out


def _layout_hint(root: Path) -> tuple[str, Hint] | None:
    """``(what root looks like, the dataset argument that reads it)``, for an error that says which layout
    it is not; None when it looks like none of them."""
    if (root / "P0").is_dir():
        return "an MSRA tree", Hint(dataset="msra")
    if (root / "train").is_dir() and (root / "train" / layouts.NYU_MAT).exists():
        return "an NYU tree", Hint(dataset="nyu")
    if (root / "Training").is_dir():
        return "an ICVL tree", Hint(dataset="icvl")
    if (root / layouts.HANDS2017_LABELS).exists() or (root / "training" / layouts.HANDS2017_LABELS).exists():
        return "a HANDS2017 tree", Hint(dataset="hands2017")
    return None


def _missing(root: Path, what: str) -> FileNotFoundError:
    """FileNotFoundError: ``root`` lacks ``what``, with the layout ``root`` looks like when it is another."""
    looks = _layout_hint(root)
    if looks is None:
        return FileNotFoundError(f"{root}: missing {what}")
    tree, hint = looks
    return with_hints(FileNotFoundError(f"{root}: missing {what} (it looks like {tree}: use {hint})"), hint)


def _need_dir(path: Path, root: Path, what: str) -> None:
    if not path.is_dir():
        raise _missing(root, f"{path} ({what})")


def _check_image_count(folder: Path, pattern_prefix: str, expected: int, labels: Path, skip_bad: bool) -> None:
    """The label file and the folder must list as many frames (unless ``skip_bad``: missing frames are skipped)."""
    with os.scandir(folder) as it:
        have = sum(1 for e in it if e.name.startswith(pattern_prefix) and e.name.endswith(".png"))
    if have != expected:
        msg = (f"{labels} lists {expected:,} frames but {folder} holds {have:,} {pattern_prefix}*.png files: "
               "the labels do not match the images")
        if not skip_bad:
            raise BadFrameError(msg)
        log.warning("%s", msg)


def _nyu_parts(root: Path, skip_bad: bool) -> tuple[list[Part], list[str]]:
    out = []
    for g, sub in enumerate(layouts.NYU_GROUP_FOLDERS):
        folder = root / sub
        _need_dir(folder, root, f"NYU's {sub} folder")
        joints = layouts.read_nyu_joints(folder)
        _check_image_count(folder, "depth_1_", joints.shape[0], folder / layouts.NYU_MAT, skip_bad)
        files = [str(folder / layouts.nyu_image_name(i)) for i in range(joints.shape[0])]
        out += _chunks("nyu", g, g, sub, root, files, joints)
    return out, list(layouts.NYU_GROUP_FOLDERS)


def _icvl_parts(root: Path, skip_bad: bool, rotated: bool = False) -> tuple[list[Part], list[str]]:
    out, names = [], []
    for g in (0, 1):
        depth = layouts.icvl_depth_folder(root, g)
        _need_dir(depth, root, "ICVL's Depth folder")
        for label_file in layouts.icvl_label_file(root, g):
            paths, joints = layouts.read_icvl_labels(label_file)
            parts = [p.split("/") for p in paths]
            keep = [i for i, p in enumerate(parts) if rotated or len(p) == 2]
            if not keep:
                raise ValueError(f"{label_file}: no frame of the original (unrotated) sequences; their label paths "
                                 "are <sequence>/image_NNNN.png")
            sequences: dict[str, list[int]] = {}
            for i in keep:
                sequences.setdefault(parts[i][0] if len(parts[i]) == 2 else "/".join(parts[i][:2]), []).append(i)
            for seq, rows in sequences.items():
                names.append(seq)
                files = [str(depth / paths[i]) for i in rows]
                frame_numbers = np.asarray(rows)
                for part in _chunks("icvl", g, len(names) - 1, f"{len(names) - 1:03d}", root, files, joints[rows]):
                    # frame = the line's position in its label file (runs are contiguous there)
                    out.append(Part(part.dataset, part.subject, part.gesture, part.chunk, part.path, part.files,
                                    part.joints, int(frame_numbers[part.first_frame])))
    return out, names


def hands2017_root(root: Path) -> Path:
    """The folder holding ``Training_Annotation.txt`` and ``images/``: ``root`` or ``root/training``."""
    if (root / layouts.HANDS2017_LABELS).exists() or not (root / "training").is_dir():
        return root
    return root / "training"


def _hands2017_parts(root: Path, skip_bad: bool) -> tuple[list[Part], list[str]]:
    base = hands2017_root(root)
    labels = base / layouts.HANDS2017_LABELS
    if not labels.exists():
        raise _missing(root, f"{labels} (HANDS2017's training annotation)")
    images = base / layouts.HANDS2017_IMAGES
    _need_dir(images, root, "HANDS2017's images folder")
    names, joints = layouts.read_hands2017_labels(labels)
    _check_image_count(images, "image_D", len(names), labels, skip_bad)
    files = [str(images / n) for n in names]
    h = layouts.hands2017_holdout_start(len(names))
    parts = _chunks("hands2017", 0, 0, "train", root, files[:h], joints[:h])
    parts += _chunks("hands2017", 1, 1, "holdout", root, files[h:], joints[h:])
    return parts, ["train", "holdout"]


def parts(dataset, root, skip_bad: bool = False, icvl_rotated: bool = False) -> tuple[list[Part], list[str]]:
    """``(parts, sequence names)`` of a NYU, ICVL or HANDS2017 tree, its label files read and checked.

    ``icvl_rotated``: also ICVL's rotated training copies (label paths of three parts; 331,006 training
    lines in all, as V2V-PoseNet and A2J train on); by default only its original frames.

    FileNotFoundError for a missing folder or label file (saying which layout the tree looks like),
    ValueError naming the file and line of a bad label, or when labels and images do not match.
    """
    info = get_dataset(dataset)
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{info.title} root {root} is not a folder")
    readers = {"nyu": _nyu_parts, "icvl": _icvl_parts, "hands2017": _hands2017_parts}
    if info.name not in readers:
        raise ValueError(f"full_frames reads {', '.join(readers)}, not {info.name!r}")
    if icvl_rotated and info.name != "icvl":
        raise ValueError(f"icvl_rotated is an ICVL option; {info.title} has no rotated copies")
    if info.name == "icvl":
        return _icvl_parts(root, skip_bad, icvl_rotated)
    return readers[info.name](root, skip_bad)


# --- cutting a frame down to the hand -------------------------------------------------------------

def crop_around_joints(image: np.ndarray, joints: np.ndarray, dataset: DatasetInfo, cube_mm: float):
    """The pixels of ``image`` whose 3D points lie in the cube of side ``cube_mm`` centred on the joints'
    bounding-box centre, cut to their bounding box: ``(crop, box)``, or ``None`` when none do."""
    c = dataset.intrinsics
    centre = (joints.min(axis=0) + joints.max(axis=0)) / 2.0
    half = cube_mm / 2.0
    corners = centre + half * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    corners = corners[corners[:, 2] > 1.0]
    if corners.size == 0:
        return None
    u = c.cx + corners[:, 0] * c.fx / corners[:, 2]
    v = c.cy - corners[:, 1] * c.fy / corners[:, 2]
    left, right = int(max(0, np.floor(u.min()))), int(min(c.width, np.ceil(u.max()) + 1))
    top, bottom = int(max(0, np.floor(v.min()))), int(min(c.height, np.ceil(v.max()) + 1))
    if right <= left or bottom <= top:
        return None
    crop = image[top:bottom, left:right]
    # The depth band first (a compare on the raw values), then x and y only for the pixels in it.
    rows, cols = np.nonzero((crop >= max(centre[2] - half, 1e-3)) & (crop <= centre[2] + half))
    d = crop[rows, cols].astype(np.float64)
    inside = (np.abs((cols + left - c.cx) * d / c.fx - centre[0]) <= half) & \
             (np.abs((c.cy - (rows + top)) * d / c.fy - centre[1]) <= half)
    mask = np.zeros(crop.shape, bool)
    mask[rows[inside], cols[inside]] = True
    if not inside.any():
        return None
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    t, b, l, r = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    out = np.where(mask, crop, 0)[t:b, l:r]
    return np.ascontiguousarray(out), np.array([left + l, top + t, left + r, top + b], np.int64)


def _segment(image: np.ndarray, joints: np.ndarray, info: DatasetInfo, cube_mm: float, backend: str):
    if info.segmentation == "joints":
        return crop_around_joints(image, joints, info, cube_mm)
    if not np.any(image > 0):
        return None
    if backend == "cpp":
        from fastv2c.voxel.cpp import segment_hand
    else:
        from fastv2c.voxel.reference import segment_hand
    crop, box = segment_hand(image, cube_mm)
    if not np.any(crop > 0):
        return None
    return np.ascontiguousarray(crop), np.asarray(box, np.int64)


def read_part(part: Part, skip_bad: bool, cube_mm: float, backend: str = "numpy") -> SequenceData:
    """Read and segment every frame of ``part``: a :class:`~fastv2c.datasets.SequenceData` of hand crops.

    A missing or bad PNG, a frame of the wrong size, or a frame with nothing in its cube raises
    ValueError/FileNotFoundError naming the file; with ``skip_bad`` the frame is left out and listed.
    """
    info = get_dataset(part.dataset)
    c = info.intrinsics
    crops, boxes, kept, skipped = [], [], [], []
    for k, path in enumerate(part.files):
        try:
            image = read_depth_png(path, ENCODING[info.name])
            if image.shape != (c.height, c.width):
                raise ValueError(f"{path}: the image is {image.shape[1]} x {image.shape[0]}, {info.title} frames are "
                                 f"{c.width} x {c.height}")
            if info.depth_unit_mm != 1.0:
                image = image.astype(np.float32) * np.float32(info.depth_unit_mm)
            cut = _segment(image, part.joints[k], info, cube_mm, backend)
            if cut is None:
                raise ValueError(f"{path}: no hand pixels (nothing within the {cube_mm:g} mm cube)")
        except (ValueError, FileNotFoundError) as exc:
            if not skip_bad:
                raise skippable(exc) from exc
            log.warning("skipped: %s", exc)
            skipped.append(Skipped((path,), 1, str(exc)))
            continue
        crops.append(cut[0].reshape(-1))
        boxes.append(cut[1])
        kept.append(k)
    boxes_arr = np.asarray(boxes, np.int64).reshape(-1, 4)
    offsets = np.zeros(len(boxes) + 1, np.int64)
    np.cumsum((boxes_arr[:, 2] - boxes_arr[:, 0]) * (boxes_arr[:, 3] - boxes_arr[:, 1]), out=offsets[1:])
    depth = np.concatenate(crops) if crops else np.zeros(0, np.uint16)
    idx = np.asarray(kept, np.int64)
    return SequenceData(part, depth, offsets, boxes_arr, np.ascontiguousarray(part.joints[idx]),
                        (part.first_frame + idx).astype(np.int32), part.count, skipped)


__all__ = ["Part", "parts", "read_part", "crop_around_joints", "hands2017_root", "PART_FRAMES"]
