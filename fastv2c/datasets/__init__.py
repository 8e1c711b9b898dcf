"""The data sets as they lie on disk: what fastv2c knows of each, and one reader per layout.

Public names (import them from here, ``from fastv2c.datasets import ...``):

- the descriptors: :class:`DatasetInfo` and one per data set (:data:`MSRA`, :data:`NYU`,
  :data:`ICVL`, :data:`HANDS2017`), :func:`get_dataset`, :func:`dataset_of`, :func:`check_model_fits`;
- what every reader returns: :class:`SequenceData`, :class:`Skipped`, and the errors ``skip_bad``
  skips (:class:`SkippableError`, :class:`BadFrameError`, :class:`MissingFrameError`, :func:`skippable`);
- the readers' entry points: :func:`read_msra`, :func:`read_sequence` (MSRA15), :func:`parts` /
  :func:`read_part` (NYU, ICVL, HANDS2017 trees), :func:`read_depth_bin`, :func:`read_depth_png`.

The modules, one per layout or file format, are public too: :mod:`~fastv2c.datasets.msra` (the
MSRA15 tree), :mod:`~fastv2c.datasets.msra_format` (its two file formats),
:mod:`~fastv2c.datasets.full_frames` (NYU, ICVL, HANDS2017 trees), :mod:`~fastv2c.datasets.layouts`
(their label files and folders), :mod:`~fastv2c.datasets.depth_png` (depth PNGs). The descriptors live in
``descriptors.py`` and the shared reader types in ``types.py``; both are re-exported here.
"""

from fastv2c.datasets.descriptors import (DATASETS, HANDS2017, ICVL, MSRA, NYU, NYU_EVAL_JOINTS, SEGMENTATIONS, SPLITS,
                                          DatasetInfo, ModelDataMismatch, check_model_fits, dataset_of, geometry_of,
                                          get_dataset)
from fastv2c.datasets.types import (BadFrameError, MissingFrameError, SequenceData, SkippableError, Skipped,
                                    skippable)
from fastv2c.datasets import depth_png, full_frames, layouts, msra, msra_format
from fastv2c.datasets.msra_format import (GESTURES, JOINT_FILE, JOINT_NAMES, MAX_DEPTH_BIN_BYTES, NUM_JOINTS,
                                          SUBJECTS, decode_depth_bin, encode_depth_bin, read_depth_bin,
                                          read_joint_txt, write_depth_bin, write_joint_txt)
from fastv2c.datasets.msra import MSRAData, MSRADataset, Sequence, read_msra, read_sequence, sequences
from fastv2c.datasets.full_frames import ENCODING, PART_FRAMES, Part, parts, read_part
from fastv2c.datasets.depth_png import MAX_PNG_BYTES, decode_depth_png, read_depth_png, write_depth_png

__all__ = [
    # descriptors
    "DATASETS", "HANDS2017", "ICVL", "MSRA", "NYU", "NYU_EVAL_JOINTS", "SEGMENTATIONS", "SPLITS", "DatasetInfo",
    "ModelDataMismatch", "check_model_fits", "dataset_of", "geometry_of", "get_dataset",
    # what readers return
    "BadFrameError", "MissingFrameError", "SequenceData", "SkippableError", "Skipped", "skippable",
    # the modules, one per layout or file format
    "depth_png", "full_frames", "layouts", "msra", "msra_format",
    # MSRA15
    "GESTURES", "JOINT_FILE", "JOINT_NAMES", "MAX_DEPTH_BIN_BYTES", "NUM_JOINTS", "SUBJECTS", "decode_depth_bin",
    "encode_depth_bin", "read_depth_bin", "read_joint_txt", "write_depth_bin", "write_joint_txt",
    "MSRAData", "MSRADataset", "Sequence", "read_msra", "read_sequence", "sequences",
    # NYU, ICVL, HANDS2017
    "ENCODING", "PART_FRAMES", "Part", "parts", "read_part",
    "MAX_PNG_BYTES", "decode_depth_png", "read_depth_png", "write_depth_png",
]
