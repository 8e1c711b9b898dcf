"""The 0.3 module paths under ``fastv2c.data`` keep working as deprecated aliases of the rooms' modules.

Every old path imports (both spellings, ``import fastv2c.data.X`` and ``from fastv2c.data import X``),
warns once with a DeprecationWarning that names the user's own import line and the new home, and
still has every public name the 0.3 module had (:data:`OLD_NAMES`, a snapshot of fastv2c 0.3.0),
each the same object as at its new home. Old pickles that name a class by its 0.3 path load.
"""

from __future__ import annotations

import importlib
import pickle
import sys
import warnings

import pytest

import fastv2c.data
from fastv2c.data import MOVED

#: The public names each ``fastv2c.data`` module defined in fastv2c 0.3.0.
OLD_NAMES = {
    "centers": """
        FIXED_SPLIT_FILES INVALID MAX_CENTER_FILE_BYTES MAX_CENTER_LINE_BYTES MSRA_RELEASES
        MSRA_SUBJECT_FRAMES_76391 MSRA_SUBJECT_FRAMES_76392 V2V_Y_DOWN center_file_name format_centers
        read_center_dir read_centers write_center_dir
    """.split(),
    "dataset": """
        StoreBatches epoch_order make_loader
    """.split(),
    "depth_png": """
        ENCODINGS MAX_PNG_BYTES MAX_SIDE decode_depth_png encode_depth_png read_depth_png
        write_depth_png
    """.split(),
    "full_frames": """
        ENCODING PART_FRAMES Part crop_around_joints hands2017_root parts read_part
    """.split(),
    "hand_model": """
        BONES Capsule Ellipsoid FINGERS FINGER_RADII FINGER_SPREAD FOREARM_LENGTH FOREARM_RADII
        GESTURE_TARGETS Gesture HandGeometry HandShape KNUCKLES MCP_ABD MCP_FLEX METACARPAL_RADII
        METACARPAL_WRIST PALM_CENTRE PALM_SEMI_AXES PIP_FLEX Pose SUBJECT_SCALE THUMB_ABD THUMB_BASE
        THUMB_BEND_PALMAR THUMB_BONES THUMB_FLEX THUMB_IP THUMB_MCP THUMB_RADII THUMB_REST_ANGLE
        THUMB_REST_TILT contact_error finger_joints forearm gesture_pose pose_hand solve_thumb_contact
        thumb_bounds thumb_joints
    """.split(),
    "layouts": """
        HANDS2017_HOLDOUT_FRACTION HANDS2017_IMAGES HANDS2017_LABELS ICVL_TEST_SEQUENCES MAX_LABEL_BYTES
        MAX_MAT_BYTES NYU_ALL_JOINTS NYU_GROUP_FOLDERS NYU_MAT check_label_joints format_labels
        hands2017_holdout_start hands2017_image_name hands2017_label_text icvl_depth_folder
        icvl_image_name icvl_label_file icvl_label_text nyu_image_name parse_labels
        read_hands2017_labels read_icvl_labels read_labels read_nyu_joints uvd_to_xyz write_nyu_joints
        xyz_to_uvd
    """.split(),
    "msra": """
        BadFrameError MSRAData MSRADataset MissingFrameError Sequence SequenceData SkippableError
        Skipped concat_sequences joint_count read_msra read_sequence sequences skippable
    """.split(),
    "msra_format": """
        DEPTH_DTYPE GESTURES HEADER_BYTES HEADER_DTYPE HEIGHT JOINT_FILE JOINT_NAMES
        MAX_COUNT_LINE_BYTES MAX_DEPTH_BIN_BYTES MAX_FRAMES MAX_IMAGE_PIXELS MAX_JOINT_LINE_BYTES
        MAX_JOINT_TXT_BYTES NUM_JOINTS SUBJECTS WIDTH decode_depth_bin depth_bin_name encode_depth_bin
        format_joint_rows open_regular_file parse_count_line parse_joint_txt read_depth_bin
        read_joint_count read_joint_text read_joint_txt read_regular_file read_up_to sequence_dir
        write_depth_bin write_joint_txt
    """.split(),
    "preprocess": """
        CHUNKS JOB MAX_LISTED_SKIPS as_store_depth preprocess process_sequence resolve_backend
        segment_crops
    """.split(),
    "render": """
        MAX_RANGE_MM NOISE_MM RayGrid capsule_hit cone_hit ellipsoid_hit plane_depth primitive_bounds
        primitive_boxes project_boxes render_depth sensor_effects union_box
    """.split(),
    "store": """
        ARRAYS FORMAT FrameStore MANIFEST MANIFEST_LOCK_WAIT_S MISMATCH MISSING OK StoreDamaged
        StoreUnverifiable UNRECORDED VERSION check_files manifest_lock_file partial_path read_manifest
        reader_files record_checksums refs_file splits store_files store_identity verify_checksums
        write_json_atomic
    """.split(),
    "synth": """
        CENTRE_U CENTRE_V CONTROL_WIDEN DEFAULT_FRAMES_PER_SEQUENCE DEPTH_MM FOREARM_RECEDE
        FORMAT_VERSION FRAMES_PER_SWEEP FULL_SUBJECT_FRAMES Frame KEYFRAME_STEP MANIFEST PITCH_DEG
        ROLL_DEG SEGMENT_HALF_DEPTH_MM STORE_FILES SequencePlan SynthOptions YAW_DEG control_points
        frame_pose frame_stats full_sequence_lengths generate plan_sequence refuse_store_folder
        render_frame render_sequence write_sequence
    """.split(),
    "synth_layouts": """
        FORMATS RECORDS generate_layout joint_map nyu_all_joints plan_layout write_task
    """.split(),
    "voxelize_store": """
        FORMAT FORMATS VERSION VoxelFile voxelize_store
    """.split(),
    "workers": """
        PR_GET_PDEATHSIG PR_SET_PDEATHSIG WATCHDOG_PERIOD_S WorkerDied dies_with_parent end_with_parent
        parent_death_signal results_of_workers set_parent_death_signal
    """.split(),
}

#: Names that left their 0.3 module for another room or module: old module -> name -> new home.
MOVED_OUT = {
    "msra": {name: "fastv2c.datasets.types" for name in
             ("BadFrameError", "MissingFrameError", "SequenceData", "SkippableError", "Skipped", "skippable")},
    "msra_format": {name: "fastv2c.files" for name in ("open_regular_file", "read_regular_file", "read_up_to")},
}

#: The public names of the 0.3 module ``fastv2c.datasets`` (now the package of that name).
OLD_DATASETS_NAMES = ("DATASETS DatasetInfo HANDS2017 ICVL MSRA ModelDataMismatch NYU NYU_EVAL_JOINTS SEGMENTATIONS "
                      "SPLITS check_model_fits dataset_of get_dataset").split()


def _forget(monkeypatch, old: str) -> None:
    """As if ``fastv2c.data.<old>`` had never been imported in this process (restored after the test)."""
    monkeypatch.delitem(sys.modules, f"fastv2c.data.{old}", raising=False)
    monkeypatch.delattr(fastv2c.data, old, raising=False)


def _import_as_user(source: str) -> tuple[dict, list[warnings.WarningMessage]]:
    """Run ``source`` as the file ``user_script.py``; its namespace and the warnings it raised."""
    namespace: dict = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(source, "user_script.py", "exec"), namespace)
    return namespace, caught


def test_the_snapshot_covers_every_old_module():
    """The 15 modules of 0.3's fastv2c/data/ are all listed, each with its new home."""
    assert sorted(OLD_NAMES) == sorted(MOVED)
    assert len(MOVED) == 15


@pytest.mark.parametrize("old", sorted(OLD_NAMES))
def test_old_path_warns_at_the_import_line_and_is_the_new_module(monkeypatch, old):
    _forget(monkeypatch, old)
    namespace, caught = _import_as_user(f"x = 1\nimport fastv2c.data.{old} as old_module\n")
    deprecations = [w for w in caught if issubclass(w.category, DeprecationWarning)]
    assert len(deprecations) == 1, [str(w.message) for w in caught]
    warning = deprecations[0]
    assert (warning.filename, warning.lineno) == ("user_script.py", 2)
    assert f"fastv2c.data.{old} is deprecated" in str(warning.message)
    assert MOVED[old] in str(warning.message)
    new = importlib.import_module(MOVED[old])
    assert namespace["old_module"] is new
    assert new.__spec__.name == MOVED[old]  # the alias leaves the module its own spec
    assert sys.modules[f"fastv2c.data.{old}"] is new


@pytest.mark.parametrize("old", sorted(OLD_NAMES))
def test_old_path_keeps_every_name_as_the_same_object(monkeypatch, old):
    _forget(monkeypatch, old)
    namespace, caught = _import_as_user(f"from fastv2c.data import {old} as old_module\n")
    assert [(w.filename, w.lineno) for w in caught if issubclass(w.category, DeprecationWarning)] == \
        [("user_script.py", 1)]
    old_module = namespace["old_module"]
    missing = [name for name in OLD_NAMES[old] if not hasattr(old_module, name)]
    assert not missing, f"fastv2c.data.{old} lost {missing}"
    room = importlib.import_module(MOVED[old].rpartition(".")[0] if MOVED[old] != "fastv2c.workers" else MOVED[old])
    for name in OLD_NAMES[old]:
        home = MOVED_OUT.get(old, {}).get(name)
        if home is not None:
            assert getattr(old_module, name) is getattr(importlib.import_module(home), name), (old, name, home)
        if name in getattr(room, "__all__", ()):
            assert getattr(old_module, name) is getattr(room, name), (old, name, room.__name__)


def test_from_import_of_names_warns_once_at_the_users_line(monkeypatch):
    _forget(monkeypatch, "store")
    namespace, caught = _import_as_user("from fastv2c.data.store import FrameStore, StoreDamaged\n"
                                        "from fastv2c.data.store import read_manifest\n")
    from fastv2c.store import FrameStore, StoreDamaged, read_manifest
    assert (namespace["FrameStore"], namespace["StoreDamaged"], namespace["read_manifest"]) == \
        (FrameStore, StoreDamaged, read_manifest)
    assert [(w.filename, w.lineno) for w in caught if issubclass(w.category, DeprecationWarning)] == \
        [("user_script.py", 1)]


def test_old_descriptor_names_are_the_packages():
    import fastv2c.datasets
    import fastv2c.datasets.descriptors as descriptors
    for name in OLD_DATASETS_NAMES:
        assert getattr(fastv2c.datasets, name) is getattr(descriptors, name), name


def test_unknown_old_path_is_still_an_import_error():
    with pytest.raises(ModuleNotFoundError, match="fastv2c.data.no_such_module"):
        importlib.import_module("fastv2c.data.no_such_module")


@pytest.mark.parametrize("old_path, name, new", [
    ("fastv2c.data.store", "FrameStore", "fastv2c.store"),
    ("fastv2c.data.msra", "SequenceData", "fastv2c.datasets"),
    ("fastv2c.data.synth", "SynthOptions", "fastv2c.synth"),
    ("fastv2c.datasets", "DatasetInfo", "fastv2c.datasets"),
])
def test_pickles_naming_an_old_class_path_load(old_path, name, new):
    """Protocol-0 pickles of a class reference, written by hand with its 0.3 module path."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        loaded = pickle.loads(f"c{old_path}\n{name}\n.".encode())
    assert loaded is getattr(importlib.import_module(new), name)


def test_nothing_in_the_package_imports_the_old_paths():
    """A subprocess imports every room (and the CLI) and never touches fastv2c.data."""
    import subprocess
    code = ("import sys, fastv2c, fastv2c.cli, fastv2c.datasets, fastv2c.synth, fastv2c.store, fastv2c.store.torch_dataset,"
            " fastv2c.runtime.estimator, fastv2c.live.sources, fastv2c.eval.evaluate, fastv2c.train.trainer;"
            " print(sorted(m for m in sys.modules if m == 'fastv2c.data' or m.startswith('fastv2c.data.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
