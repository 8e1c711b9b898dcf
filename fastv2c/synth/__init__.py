"""The synthetic data sets: an articulated hand, a depth renderer with a sensor model, and writers of each layout.

Public names (import them from here, ``from fastv2c.synth import ...``):

- writing a tree: :func:`generate` (MSRA15) and :func:`generate_layout` (any of :data:`FORMATS`:
  MSRA15, NYU, ICVL, HANDS2017), both taking :class:`SynthOptions`;
- the sequences themselves, a pure function of their keys: :func:`plan_sequence`,
  :func:`render_frame`, :func:`render_sequence`, :func:`full_sequence_lengths`;
- the hand and the renderer: the modules :mod:`~fastv2c.synth.hand_model` (skeleton, joint ranges,
  subjects, gestures) and :mod:`~fastv2c.synth.render` (ray casting, and :func:`sensor_effects`:
  noise, whole millimetres, lost and mixed edge pixels, holes).

``generator.py`` holds the sequences and the MSRA15 writer, ``layout_writers.py`` the same sequences
written as NYU, ICVL and HANDS2017 trees.
"""

from fastv2c.synth import hand_model, render
from fastv2c.synth.render import NOISE_MM, sensor_effects
from fastv2c.synth.generator import (DEFAULT_FRAMES_PER_SEQUENCE, FULL_SUBJECT_FRAMES, MANIFEST, Frame, SequencePlan,
                                     SynthOptions, frame_stats, full_sequence_lengths, generate, plan_sequence,
                                     render_frame, render_sequence)
from fastv2c.synth.layout_writers import FORMATS, generate_layout, joint_map

__all__ = [
    "hand_model", "render", "NOISE_MM", "sensor_effects",
    "DEFAULT_FRAMES_PER_SEQUENCE", "FULL_SUBJECT_FRAMES", "MANIFEST", "Frame", "SequencePlan", "SynthOptions",
    "frame_stats", "full_sequence_lengths", "generate", "plan_sequence", "render_frame", "render_sequence",
    "FORMATS", "generate_layout", "joint_map",
]
