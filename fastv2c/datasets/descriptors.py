"""What fastv2c knows about each data set and its camera: one :class:`DatasetInfo` per data set.

The readers, the store, the model config, the evaluation, the plots, the synthetic writers and
the live camera sources all take these facts from here, so each data set keeps its own camera,
joint set, joint order and split rule, and nothing downstream assumes MSRA's.

Coordinates inside fastv2c are always camera millimetres with x right, y UP and z the depth
(positive), whatever a data set's files use: ``x = (u - cx) * d / fx``, ``y = (cy - v) * d / fy``.
A reader converts its files into this frame once, a writer back.

``results_camera`` is the rounded camera the field's comparison repository of published
results uses to turn its ``(u, v, d)`` results files into millimetres (its NYU camera has a
negative fy; the sign only mirrors y, so distances, and so scores, do not depend on it).
"""

from __future__ import annotations

from dataclasses import dataclass

from fastv2c.spec import CUBE_MM, GRID, MARGIN, MSRA_INTRINSICS, Geometry, Intrinsics, VoxelGrid

#: Ways a data set's frames are cut down to the hand before they enter the store.
SEGMENTATIONS = ("none", "nearest", "joints")
#: Ways a data set is split into training and test frames.
SPLITS = ("subjects", "fixed", "holdout")


def _chain_edges(root: int, chains) -> tuple[tuple[int, int], ...]:
    """Bones of a hand whose fingers are joint chains hanging off ``root``: ``(parent, child)`` pairs."""
    edges = []
    for chain in chains:
        prev = root
        for j in chain:
            edges.append((prev, j))
            prev = j
    return tuple(edges)


@dataclass(frozen=True)
class DatasetInfo:
    """One data set: its camera, depth unit, joints, skeleton and how it is split.

    Attributes:
        name: the short name used on the command line (``--dataset``) and in store manifests.
        title: the data set's full name, for plots and messages.
        intrinsics: the camera of its depth images (focal lengths, principal point, image size).
        depth_unit_mm: millimetres per unit of its stored depth values.
        joint_names: the joints in the order fastv2c stores, trains, predicts and writes them.
        edges: the skeleton as ``(parent, child)`` joint indices, for the plots.
        groups: the store's frame groups: MSRA's subjects, or ``("train", "test")``.
        split: ``"subjects"`` (leave one group out: every group is a fold), ``"fixed"`` (train
            on group 0, test on group 1) or ``"holdout"`` (like fixed, group 1 a documented part
            of the training set held out because the test truth is not public).
        default_test_group: the fold the commands use when none is named.
        cube_mm: side of the cube around the reference point (the voxel grid's extent).
        segmentation: ``"none"`` (the files hold hand crops), ``"nearest"`` (full frames: the
            nearest blob within the cube's depth band) or ``"joints"`` (full frames: the cube
            around the ground-truth joints' centre, the field's crop for NYU, whose frames show
            the whole upper body).
        results_camera: ``(fx, fy, cx, cy)`` the comparison repository converts results with.
        right_hand: whether the data set shows right hands (all four do).
    """

    name: str
    title: str
    intrinsics: Intrinsics
    depth_unit_mm: float
    joint_names: tuple[str, ...]
    edges: tuple[tuple[int, int], ...]
    groups: tuple[str, ...]
    split: str
    default_test_group: int
    cube_mm: float
    segmentation: str
    results_camera: tuple[float, float, float, float]
    right_hand: bool = True

    def __post_init__(self) -> None:
        j = len(self.joint_names)
        if j < 1 or len(set(self.joint_names)) != j:
            raise ValueError(f"{self.name}: joint names must be unique and at least one, got {self.joint_names}")
        if any(not (0 <= a < j and 0 <= b < j) for a, b in self.edges):
            raise ValueError(f"{self.name}: skeleton edges must index the {j} joints")
        if self.split not in SPLITS:
            raise ValueError(f"{self.name}: split must be one of {SPLITS}, got {self.split!r}")
        if self.segmentation not in SEGMENTATIONS:
            raise ValueError(f"{self.name}: segmentation must be one of {SEGMENTATIONS}, got {self.segmentation!r}")
        if not 0 <= self.default_test_group < len(self.groups):
            raise ValueError(f"{self.name}: default_test_group must index the groups {self.groups}")
        if self.split != "subjects" and len(self.groups) != 2:
            raise ValueError(f"{self.name}: a {self.split} split needs exactly two groups (train, test)")

    @property
    def joints(self) -> int:
        """Number of joints J."""
        return len(self.joint_names)

    def geometry(self, grid: int = GRID, margin: int = MARGIN) -> Geometry:
        """This data set's camera and cube at grid side ``grid`` with crop ``margin``."""
        return Geometry(self.intrinsics, VoxelGrid(cube_mm=self.cube_mm, grid=grid, margin=margin))

    @property
    def test_groups(self) -> tuple[int, ...]:
        """The groups that may be held out: every one for leave-one-out, else the test group."""
        return tuple(range(len(self.groups))) if self.split == "subjects" else (1,)

    def check_test_group(self, k) -> int:
        """``k`` as an int when it is a valid held-out group of this data set, else ValueError."""
        if isinstance(k, bool) or not isinstance(k, int) and not hasattr(k, "__index__"):
            raise ValueError(f"{self.name}: the held-out group must be an integer, got {k!r}")
        k = int(k)
        if k not in self.test_groups:
            if self.split == "subjects":
                raise ValueError(f"{self.name}: the held-out subject (test_subject) must be in 0..{len(self.groups) - 1}, got {k}")
            raise ValueError(f"{self.name} has a {self.split} split: its test frames are group 1 "
                             f"({self.groups[1]!r}), so the held-out group (test_subject) must be 1, got {k}")
        return k


_MSRA_JOINTS = ("wrist",) + tuple(f"{finger}_{part}" for finger in ("index", "middle", "ring", "little", "thumb")
                                  for part in ("mcp", "pip", "dip", "tip"))

MSRA = DatasetInfo(
    name="msra", title="MSRA Hand Gesture (2015)", intrinsics=MSRA_INTRINSICS, depth_unit_mm=1.0,
    joint_names=_MSRA_JOINTS,
    edges=_chain_edges(0, [range(1 + 4 * f, 5 + 4 * f) for f in range(5)]),
    groups=tuple(f"P{i}" for i in range(9)), split="subjects", default_test_group=3, cube_mm=CUBE_MM,
    segmentation="none", results_camera=(241.42, 241.42, 160.0, 120.0))

# NYU: the 14 of its 36 joints the field evaluates, in the comparison repository's order: each
# finger's tip then middle joint, little finger first (NYU's F1..F4 _KNU3_A, _KNU2_B); the thumb's
# tip, middle and root (TH_KNU3_A, TH_KNU3_B, TH_KNU2_B); PALM_1..3 (back of the wrist, wrist, palm).
_NYU_JOINTS = ("little_tip", "little_mid", "ring_tip", "ring_mid", "middle_tip", "middle_mid",
               "index_tip", "index_mid", "thumb_tip", "thumb_mid", "thumb_root", "wrist_back", "wrist", "palm")
#: Indices of :data:`_NYU_JOINTS` among the 36 joints of NYU's ``joint_data.mat``.
NYU_EVAL_JOINTS = (0, 3, 6, 9, 12, 15, 18, 21, 24, 25, 27, 30, 31, 32)

NYU = DatasetInfo(
    name="nyu", title="NYU Hand Pose", depth_unit_mm=1.0,
    intrinsics=Intrinsics(fx=588.036865, fy=587.075073, cx=320.0, cy=240.0, width=640, height=480),
    joint_names=_NYU_JOINTS,
    edges=((13, 1), (1, 0), (13, 3), (3, 2), (13, 5), (5, 4), (13, 7), (7, 6), (13, 10), (10, 9), (9, 8),
           (13, 11), (13, 12)),
    groups=("train", "test"), split="fixed", default_test_group=1, cube_mm=300.0,
    segmentation="joints", results_camera=(588.03, -587.07, 320.0, 240.0))

_ICVL_JOINTS = ("palm", "thumb_root", "thumb_mid", "thumb_tip", "index_root", "index_mid", "index_tip",
                "middle_root", "middle_mid", "middle_tip", "ring_root", "ring_mid", "ring_tip",
                "little_root", "little_mid", "little_tip")

ICVL = DatasetInfo(
    name="icvl", title="ICVL Hand Posture", depth_unit_mm=1.0,
    intrinsics=Intrinsics(fx=240.99, fy=240.96, cx=160.0, cy=120.0, width=320, height=240),
    joint_names=_ICVL_JOINTS, edges=_chain_edges(0, [range(1 + 3 * f, 4 + 3 * f) for f in range(5)]),
    groups=("train", "test"), split="fixed", default_test_group=1, cube_mm=250.0,
    segmentation="nearest", results_camera=(240.99, 240.96, 160.0, 120.0))

# HANDS2017 (BigHand2.2M): wrist, the five MCPs (thumb first), then each finger's PIP, DIP, TIP.
_FINGERS_T = ("thumb", "index", "middle", "ring", "little")
_HANDS2017_JOINTS = ("wrist",) + tuple(f"{f}_mcp" for f in _FINGERS_T) + tuple(
    f"{f}_{p}" for f in _FINGERS_T for p in ("pip", "dip", "tip"))

HANDS2017 = DatasetInfo(
    name="hands2017", title="HANDS 2017 challenge (BigHand2.2M)", depth_unit_mm=1.0,
    intrinsics=Intrinsics(fx=475.065948, fy=475.065857, cx=315.944855, cy=245.287079, width=640, height=480),
    joint_names=_HANDS2017_JOINTS,
    edges=tuple((0, 1 + f) for f in range(5)) + tuple(
        (1 + f, 6 + 3 * f) for f in range(5)) + tuple((6 + 3 * f + k, 7 + 3 * f + k) for f in range(5) for k in range(2)),
    groups=("train", "holdout"), split="holdout", default_test_group=1, cube_mm=CUBE_MM,
    segmentation="nearest", results_camera=(475.065948, 475.065857, 315.944855, 245.287079))

#: Every data set fastv2c reads, by name.
DATASETS = {d.name: d for d in (MSRA, NYU, ICVL, HANDS2017)}


def get_dataset(name) -> DatasetInfo:
    """The :class:`DatasetInfo` named ``name`` (a DatasetInfo passes through); ValueError naming the choices."""
    if isinstance(name, DatasetInfo):
        return name
    try:
        return DATASETS[str(name).lower()]
    except KeyError:
        raise ValueError(f"unknown data set {name!r}; fastv2c knows {', '.join(DATASETS)}") from None


def dataset_of(manifest_or_config: dict) -> DatasetInfo:
    """The data set a store manifest or checkpoint config names (MSRA for those written before the key existed)."""
    return get_dataset(manifest_or_config.get("dataset", "msra"))


def geometry_of(manifest_or_config: dict) -> Geometry:
    """The :class:`~fastv2c.spec.Geometry` a store manifest or checkpoint config records; a key it lacks
    (written before the key existed) is its data set's (:func:`dataset_of`)."""
    return Geometry.from_config(manifest_or_config, default=dataset_of(manifest_or_config).geometry())


class ModelDataMismatch(ValueError):
    """A trained network meets data it was not made for: another data set, joint count or cube.

    ``trained`` is the network's data set, ``dataset`` the data's (both :class:`DatasetInfo`)."""

    def __init__(self, message: str, trained: DatasetInfo, dataset: DatasetInfo):
        super().__init__(message)
        self.trained, self.dataset = trained, dataset


def check_model_fits(config: dict, dataset: DatasetInfo, cube_mm: float, *, model: str, data: str) -> None:
    """Raise :class:`ModelDataMismatch` unless the network of checkpoint ``config`` was trained on
    ``dataset`` with its joints and a ``cube_mm`` cube. ``model`` and ``data`` name the two in the
    message (e.g. the checkpoint's path and ``"store PATH"``), which gives both sides in full."""
    trained = dataset_of(config)
    joints = int(config.get("joints", trained.joints))
    cube = float(config.get("cube_mm", trained.cube_mm))
    if trained.name == dataset.name and joints == dataset.joints and abs(cube - float(cube_mm)) <= 1e-6:
        return
    raise ModelDataMismatch(f"{model} is a network for {trained.title} ({joints} joints, {cube:g} mm cube) but "
                            f"{data} holds {dataset.title} ({dataset.joints} joints, {float(cube_mm):g} mm cube)",
                            trained, dataset)


__all__ = ["DatasetInfo", "DATASETS", "MSRA", "NYU", "ICVL", "HANDS2017", "NYU_EVAL_JOINTS", "get_dataset",
           "dataset_of", "geometry_of", "SEGMENTATIONS", "SPLITS", "ModelDataMismatch", "check_model_fits"]
