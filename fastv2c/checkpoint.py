"""Training checkpoints (.pt, resumable) and final weights (.safetensors), both written atomically.

A ``.pt`` checkpoint is a dict::

    format     "fastv2c-checkpoint", version 1
    config     the training config (plain JSON types; see :func:`load_model`)
    model      the network's state_dict (unwrapped from DDP)
    optimizer  optimizer state_dict
    scaler     torch.amp.GradScaler state_dict (empty when disabled)
    scheduler  LR scheduler state_dict or None
    rng        one entry per rank: torch CPU, CUDA, NumPy and Python RNG states
    position   {"epoch", "batch", "step"}: the next batch to train is (epoch, batch)

The ``.safetensors`` file holds the state_dict with the config JSON in its metadata under "config".
"""

from __future__ import annotations

import json
import os
import random
import tempfile
from pathlib import Path

import numpy as np
import torch

FORMAT = "fastv2c-checkpoint"
VERSION = 1

#: Keys every model config carries (what evaluation/prediction need to rebuild the pipeline).
CONFIG_KEYS = ("grid", "cube_mm", "margin", "joints", "head", "intrinsics", "ref_source", "test_subject",
               "augment", "seed")


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` on a temp file beside ``path``, fsync it, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def rng_state() -> dict:
    """This process's RNG states (torch CPU and CUDA, NumPy global, Python ``random``)."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": (np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` saved."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(path, state: dict) -> None:
    """Write a training checkpoint atomically (temp file + ``os.replace``)."""
    state = dict(state, format=FORMAT, version=VERSION)
    _atomic_write(Path(path), lambda tmp: torch.save(state, tmp))


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a ``.pt`` checkpoint written by :func:`save_checkpoint` (tensors only, no pickled code)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is not a readable fastv2c .pt checkpoint "
                         f"(truncated or not written by fastv2c?): {exc}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} is not a fastv2c checkpoint (missing format={FORMAT!r})")
    if state.get("version") != VERSION:
        raise ValueError(f"checkpoint {path} has version {state.get('version')!r}; this fastv2c reads version {VERSION}")
    for key in ("config", "model", "position"):
        if key not in state:
            raise ValueError(f"checkpoint {path} lacks {key!r}")
    return state


def save_safetensors(path, state_dict: dict, config: dict) -> None:
    """Final weights as safetensors, the config JSON in the metadata (atomic)."""
    from safetensors.torch import save_file
    tensors = {k: v.detach().cpu().contiguous() for k, v in state_dict.items()}
    meta = {"format": FORMAT, "config": json.dumps(config, sort_keys=True)}
    _atomic_write(Path(path), lambda tmp: save_file(tensors, tmp, metadata=meta))


def _read_safetensors(path: Path):
    from safetensors import safe_open
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:
        raise ValueError(f"{path} is not a readable safetensors file (truncated?): {exc}") from None
    if "config" not in meta:
        raise ValueError(f"{path} has no 'config' in its safetensors metadata; not written by fastv2c")
    return tensors, json.loads(meta["config"])


def load_model(path, device="cpu"):
    """Rebuild the trained network from a ``.pt`` checkpoint or a ``.safetensors`` file.

    Returns ``(model, config)``: the :class:`~fastv2c.model.FastV2CNet` in eval mode on ``device``,
    and the config dict with at least :data:`CONFIG_KEYS` (grid, cube_mm, margin, joints, head,
    intrinsics (dict fx, fy, cx, cy, width, height), ref_source, test_subject, augment (dict of
    ranges or None), seed).
    """
    from .model import build_model
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if path.suffix == ".safetensors" or (len(head) == 8 and not head.startswith(b"PK")):
        tensors, config = _read_safetensors(path)
    else:
        state = load_checkpoint(path)
        tensors, config = state["model"], state["config"]
    missing = [k for k in CONFIG_KEYS if k not in config]
    if missing:
        raise ValueError(f"{path}: config lacks {missing}")
    model = build_model(config)
    try:
        model.load_state_dict(tensors)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit FastV2CNet(grid={config['grid']}, head={config['head']!r}): {exc}") from None
    return model.to(device).eval(), config
