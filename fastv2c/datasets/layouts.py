"""The on-disk layouts of NYU, ICVL and HANDS2017, read and written in one place.

The synthetic writers (:mod:`fastv2c.synth.layout_writers`) write with these functions and the
readers (:mod:`fastv2c.datasets.full_frames`) parse with them, so both share one definition of each
data set's files. Joints come out in fastv2c's camera frame (mm, x right, y up, z positive;
:mod:`fastv2c.datasets`), in the data set's joint order.

NYU Hand Pose (``ROOT/train``, ``ROOT/test``):
    ``depth_1_0000001.png`` ... (camera 1 of 3; 8-bit RGB, depth mm = green * 256 + blue) and
    ``joint_data.mat`` with ``joint_xyz`` ``(3 cameras, N, 36, 3)`` mm, y up (and ``joint_uvd``);
    the field evaluates 14 of the 36 joints (:data:`fastv2c.datasets.NYU_EVAL_JOINTS`). Reading
    and writing ``.mat`` files needs SciPy (``pip install 'fastv2c[datasets]'``).
ICVL Hand Posture (``ROOT/Training``, ``ROOT/Testing``):
    ``Training/Depth/<sequence>/image_NNNN.png`` with ``Training/labels.txt``, and
    ``Testing/Depth/test_seq_{1,2}/image_NNNN.png`` with ``Testing/test_seq_{1,2}.txt``: 16-bit
    greyscale depth mm; each label line is the image path relative to ``Depth/`` and 16 joints as
    ``u v d`` (pixels, mm).
HANDS2017 (``ROOT``):
    ``images/image_D00000001.png`` ... (16-bit greyscale depth mm) and ``Training_Annotation.txt``:
    each line the image name and 21 joints ``x y z`` mm in the camera frame with y DOWN
    (``v = cy + fy * y / z``), which the reader flips to fastv2c's y up.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from fastv2c.checks import bad_joint_row
from fastv2c.datasets.descriptors import HANDS2017, ICVL, NYU, NYU_EVAL_JOINTS, DatasetInfo
from fastv2c.files import read_regular_file

#: Largest label file read (bytes): HANDS2017's 957,032 lines of 63 numbers are about 600 MB.
MAX_LABEL_BYTES = 2 * 2**30
#: Largest ``joint_data.mat`` read (bytes).
MAX_MAT_BYTES = 1 * 2**30
#: Joints in NYU's ``joint_data.mat``.
NYU_ALL_JOINTS = 36
NYU_GROUP_FOLDERS = ("train", "test")
NYU_MAT = "joint_data.mat"
ICVL_TEST_SEQUENCES = ("test_seq_1", "test_seq_2")
HANDS2017_LABELS = "Training_Annotation.txt"
HANDS2017_IMAGES = "images"
#: HANDS2017's held-out part: the last 1/20 of its training annotation (a contiguous block, so no
#: held-out frame has a near-copy among the training frames a few frames away).
HANDS2017_HOLDOUT_FRACTION = 0.05


def nyu_image_name(i: int) -> str:
    """File name of NYU frame ``i`` (0-based) of camera 1: ``depth_1_0000001.png`` for i = 0."""
    return f"depth_1_{i + 1:07d}.png"


def hands2017_image_name(i: int) -> str:
    """File name of HANDS2017 frame ``i`` (0-based): ``image_D00000001.png`` for i = 0."""
    return f"image_D{i + 1:08d}.png"


def icvl_image_name(sequence: str, i: int) -> str:
    """Label-file path of ICVL frame ``i`` (0-based) of ``sequence``, relative to ``Depth/``."""
    return f"{sequence}/image_{i:04d}.png"


def hands2017_holdout_start(n: int) -> int:
    """Index of the first held-out frame among HANDS2017's ``n`` training frames."""
    return n - int(round(n * HANDS2017_HOLDOUT_FRACTION)) if n > 1 else n


# --- label text files -------------------------------------------------------------------------

def parse_labels(data: bytes, path, values: int, named: bool = True) -> tuple[list[str], np.ndarray]:
    """Lines of ``[name] v1 ... v_values`` -> ``(names, (N, values) float64)``.

    ValueError naming the file and line for a wrong number of values, a value that is not a finite
    number, or no lines at all. Blank lines at the end are ignored.
    """
    path = os.fspath(path)
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text label file (byte {exc.start} is not ASCII)") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise ValueError(f"{path}: the label file is empty")
    if named:
        split = [line.split(None, 1) for line in lines]
        names = [p[0] if p else "" for p in split]
        numbers = [p[1] if len(p) > 1 else "" for p in split]
    else:
        names, numbers = [], lines
    try:
        with warnings.catch_warnings():  # a token that is not a number ends the parse: found below
            warnings.simplefilter("ignore", DeprecationWarning)
            flat = np.fromstring(" ".join(numbers), dtype=np.float64, sep=" ")
    except ValueError:
        flat = np.zeros(0)
    if flat.size != len(lines) * values or any(len(t.split()) != values for t in numbers[:1]):
        _bad_line(path, numbers, values, named)
    arr = flat.reshape(len(lines), values)
    if not np.all(np.isfinite(arr)):
        row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{path}, line {row + 1}: a value is not finite (NaN or inf)")
    return names, arr


def _bad_line(path: str, numbers: list[str], values: int, named: bool):
    """Raise the ValueError naming the first line with the wrong count or a non-number."""
    for row, line in enumerate(numbers):
        tokens = line.split()
        if len(tokens) != values:
            what = f"{len(tokens)} values after the image name" if named else f"{len(tokens)} values"
            raise ValueError(f"{path}, line {row + 1}: {what}, expected {values}")
        for token in tokens:
            try:
                float(token)
            except ValueError:
                raise ValueError(f"{path}, line {row + 1}: {token[:40]!r} is not a number") from None
    raise ValueError(f"{path}: the label file does not parse")  # unreachable: the count or a token is off


def format_labels(names, rows) -> str:
    """Inverse of :func:`parse_labels`: one line per row (name first when ``names`` is given)."""
    rows = np.asarray(rows, dtype=np.float64)
    body = [" ".join(f"{v:.4f}" for v in row) for row in rows]
    if names is None:
        return "\n".join(body) + "\n"
    return "\n".join(f"{n} {b}" for n, b in zip(names, body)) + "\n"


def read_labels(path, values: int, named: bool = True) -> tuple[list[str], np.ndarray]:
    """:func:`parse_labels` of the regular file ``path``."""
    return parse_labels(read_regular_file(path, MAX_LABEL_BYTES, "label file"), path, values, named)


# --- coordinates --------------------------------------------------------------------------------

def uvd_to_xyz(uvd: np.ndarray, dataset: DatasetInfo) -> np.ndarray:
    """``(..., 3)`` pixels + depth mm -> camera mm (y up) with the data set's camera."""
    from fastv2c.voxel.reference import pixels_to_points

    uvd = np.asarray(uvd, np.float64)
    return pixels_to_points(uvd.reshape(-1, 3), dataset.intrinsics).reshape(uvd.shape)


def xyz_to_uvd(xyz: np.ndarray, dataset: DatasetInfo) -> np.ndarray:
    """Inverse of :func:`uvd_to_xyz`."""
    from fastv2c.voxel.reference import points_to_pixels

    xyz = np.asarray(xyz, np.float64)
    return points_to_pixels(xyz.reshape(-1, 3), dataset.intrinsics).reshape(xyz.shape)


# --- NYU -----------------------------------------------------------------------------------------

def _scipy_io():
    try:
        import scipy.io
    except ImportError:
        raise ImportError("reading and writing NYU's joint_data.mat needs SciPy: pip install 'fastv2c[datasets]' "
                          "(or pip install scipy)") from None
    return scipy.io


def read_nyu_joints(folder) -> np.ndarray:
    """The 14 evaluated joints of camera 1 in ``folder/joint_data.mat``: ``(N, 14, 3)`` float64 mm, y up."""
    import io

    path = Path(folder) / NYU_MAT
    data = read_regular_file(path, MAX_MAT_BYTES, "NYU joint file")
    try:
        mat = _scipy_io().loadmat(io.BytesIO(data), variable_names=["joint_xyz"])
    except ImportError:
        raise
    except Exception as exc:
        raise ValueError(f"{path}: not a readable MATLAB file: {exc}") from None
    xyz = mat.get("joint_xyz")
    if xyz is None:
        raise ValueError(f"{path}: no joint_xyz variable (NYU's joint_data.mat holds joint_xyz and joint_uvd)")
    xyz = np.asarray(xyz)
    if xyz.ndim != 4 or xyz.shape[2] != NYU_ALL_JOINTS or xyz.shape[3] != 3 or xyz.shape[0] < 1:
        raise ValueError(f"{path}: joint_xyz has shape {xyz.shape}, expected (cameras, N, {NYU_ALL_JOINTS}, 3)")
    joints = xyz[0][:, NYU_EVAL_JOINTS, :].astype(np.float64)
    bad = bad_joint_row(joints)
    if bad is not None:
        raise ValueError(f"{path}: joint_xyz of frame {bad[0]} holds {bad[1]}")
    return joints


def write_nyu_joints(folder, joints_all: np.ndarray, dataset: DatasetInfo = NYU) -> Path:
    """Write ``joint_data.mat`` for camera 1 from ``(N, 36, 3)`` mm (y up): ``joint_xyz`` and ``joint_uvd``,
    each ``(1, N, 36, 3)``, atomically."""
    from fastv2c.files import atomic_write

    joints_all = np.asarray(joints_all, np.float64)
    if joints_all.ndim != 3 or joints_all.shape[1:] != (NYU_ALL_JOINTS, 3):
        raise ValueError(f"NYU joints must have shape (N, {NYU_ALL_JOINTS}, 3), got {joints_all.shape}")
    sio = _scipy_io()
    mat = {"joint_xyz": joints_all[None], "joint_uvd": xyz_to_uvd(joints_all, dataset)[None],
           "joint_names": np.array([f"joint{j}" for j in range(NYU_ALL_JOINTS)], dtype=object)}
    return atomic_write(Path(folder) / NYU_MAT, lambda tmp: sio.savemat(tmp, mat, do_compression=True))


# --- ICVL ----------------------------------------------------------------------------------------

def icvl_label_file(root, group: int) -> list[Path]:
    """The label files of ICVL group 0 (training: ``Training/labels.txt``) or 1 (the two test files)."""
    root = Path(root)
    if group == 0:
        return [root / "Training" / "labels.txt"]
    return [root / "Testing" / f"{s}.txt" for s in ICVL_TEST_SEQUENCES]


def icvl_depth_folder(root, group: int) -> Path:
    return Path(root) / ("Training" if group == 0 else "Testing") / "Depth"


def check_label_joints(joints_mm: np.ndarray, path) -> np.ndarray:
    """``joints_mm`` ``(N, J, 3)`` of a label file's lines, or ValueError naming ``path`` and the line of the
    first frame with a coordinate not finite or beyond :data:`~fastv2c.spec.MAX_JOINT_MM`."""
    bad = bad_joint_row(joints_mm)
    if bad is not None:
        raise ValueError(f"{os.fspath(path)}, line {bad[0] + 1}: {bad[1]}")
    return joints_mm


def read_icvl_labels(path) -> tuple[list[str], np.ndarray]:
    """``(image paths relative to Depth/, (N, 16, 3) mm y up)`` of one ICVL label file."""
    names, rows = read_labels(path, 3 * ICVL.joints)
    return names, check_label_joints(uvd_to_xyz(rows.reshape(-1, ICVL.joints, 3), ICVL), path)


def icvl_label_text(names, joints_mm) -> str:
    """ICVL label lines for ``names`` and ``(N, 16, 3)`` mm joints (y up)."""
    return format_labels(names, xyz_to_uvd(np.asarray(joints_mm), ICVL).reshape(len(names), -1))


# --- HANDS2017 -------------------------------------------------------------------------------------

def read_hands2017_labels(path) -> tuple[list[str], np.ndarray]:
    """``(image names, (N, 21, 3) mm y up)`` of ``Training_Annotation.txt``."""
    names, rows = read_labels(path, 3 * HANDS2017.joints)
    joints = rows.reshape(-1, HANDS2017.joints, 3)
    joints[..., 1] *= -1.0  # the file's y points down
    return names, check_label_joints(joints, path)


def hands2017_label_text(names, joints_mm) -> str:
    """``Training_Annotation.txt`` lines for ``names`` and ``(N, 21, 3)`` mm joints (y up)."""
    joints = np.array(joints_mm, np.float64)
    joints[..., 1] *= -1.0
    return format_labels(names, joints.reshape(len(names), -1))


__all__ = ["parse_labels", "format_labels", "read_labels", "uvd_to_xyz", "xyz_to_uvd", "read_nyu_joints",
           "write_nyu_joints", "read_icvl_labels", "icvl_label_text", "read_hands2017_labels", "hands2017_label_text",
           "nyu_image_name", "hands2017_image_name", "icvl_image_name", "hands2017_holdout_start"]
