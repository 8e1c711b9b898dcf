"""The weights' file formats and the one reader of a trained network, :func:`load_model`.

Two files hold a trained FastV2CNet:

- ``.safetensors``: the state dict with the config JSON in its metadata under ``"config"``;
- ``.pt``: a resumable training checkpoint (written by :mod:`fastv2c.train.checkpoint`), a dict
  with ``format`` ``"fastv2c-checkpoint"``, ``version``, ``config``, ``model`` and the optimizer state.

A config's ``layout`` names the state-dict layout (:func:`fastv2c.nn.model.upgrade_state_dict`), so
0.1.0 files, written before the network's parts had names, still load.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from fastv2c.files import write_bytes_atomic
from fastv2c.nn.model import build_model, upgrade_state_dict

#: The checkpoint shipped with the package: FastV2CNet (integral head) and its fold-3 LocalizationNet.
SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED_MODEL = SHIPPED_WEIGHTS_DIR / "model.safetensors"
SHIPPED_LOCALIZER = SHIPPED_WEIGHTS_DIR / "loc-fold3.safetensors"
#: ``sha256sum`` lines of the shipped files (``sha256sum -c SHA256SUMS`` in that folder checks them too).
SHIPPED_SUMS = SHIPPED_WEIGHTS_DIR / "SHA256SUMS"

CHECKPOINT_FORMAT = "fastv2c-checkpoint"
CHECKPOINT_VERSION = 1

#: Keys every model config carries (what evaluation/prediction need to rebuild the pipeline).
CONFIG_KEYS = ("grid", "cube_mm", "margin", "joints", "head", "intrinsics", "ref_source", "test_subject",
               "augment", "seed")



class DamagedWeights(ValueError):
    """A shipped weights file is missing or its bytes are not the ones the package was released with."""


def shipped_weights() -> tuple[Path, Path]:
    """``(model, localizer)``: the paths of the pretrained pair shipped in the installed package, each
    checked against its sha256 in ``SHA256SUMS`` (:class:`DamagedWeights` names a missing or damaged file).

    Works from any working directory and from an installed wheel: the paths are the package's own.
    """
    from fastv2c.files import file_checksum

    expected = _read_sums(SHIPPED_SUMS)
    for path in (SHIPPED_MODEL, SHIPPED_LOCALIZER):
        if path.name not in expected:
            raise DamagedWeights(f"{SHIPPED_SUMS} lists no sha256 for {path.name}; reinstall fastv2c")
        if not path.is_file():
            raise DamagedWeights(f"shipped weights {path} are missing; reinstall fastv2c")
        got = file_checksum(path).split(":", 1)[1]
        if got != expected[path.name]:
            raise DamagedWeights(f"shipped weights {path} are damaged: sha256 {got[:16]}..., expected "
                                 f"{expected[path.name][:16]}... ({SHIPPED_SUMS.name}); reinstall fastv2c")
    return SHIPPED_MODEL, SHIPPED_LOCALIZER


def _read_sums(path: Path) -> dict[str, str]:
    """``{file name: sha256 hex}`` of a ``sha256sum`` output file."""
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DamagedWeights(f"cannot read the shipped weights' checksums {path}: {exc}; reinstall fastv2c") from None
    sums = {}
    for line in lines:
        digest, _, name = line.strip().partition("  ")
        if len(digest) != 64 or not name:
            raise DamagedWeights(f"{path}: not a sha256sum line: {line!r}; reinstall fastv2c")
        sums[name.lstrip("*")] = digest.lower()
    return sums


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
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is not a fastv2c checkpoint (missing format={CHECKPOINT_FORMAT!r})")
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path} has version {state.get('version')!r}; this fastv2c reads version {CHECKPOINT_VERSION}")
    for key in ("config", "model", "position"):
        if key not in state:
            raise ValueError(f"checkpoint {path} lacks {key!r}")
    return state


def save_safetensors(path, state_dict: dict, config: dict) -> None:
    """Final weights as safetensors, the config JSON in the metadata (atomic). The config should carry
    ``layout`` (:data:`fastv2c.nn.model.LAYOUT`); files without it are read as layout 1 (fastv2c 0.1.0).

    The same tensors and config give the same bytes (:func:`canonical_safetensors`)."""
    from safetensors.torch import save
    tensors = {k: v.detach().cpu().contiguous() for k, v in state_dict.items()}
    meta = {"format": CHECKPOINT_FORMAT, "config": json.dumps(config, sort_keys=True)}
    # Serialized in memory, written with write(): a full disk is then an OSError naming the file.
    write_bytes_atomic(Path(path), canonical_safetensors(save(tensors, metadata=meta)))


def canonical_safetensors(data: bytes) -> bytes:
    """The same safetensors file with its JSON header's keys sorted (metadata entries, then tensors by name).

    safetensors writes the metadata from a hash map whose order changes from call to call, so two
    identical runs gave different bytes; the tensor data and its offsets are kept as they are, and the
    header is padded with spaces to a multiple of 8 bytes, as safetensors pads it.
    """
    size = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + size])
    meta = header.pop("__metadata__", None)
    ordered = {} if meta is None else {"__metadata__": dict(sorted(meta.items()))}
    ordered.update(sorted(header.items()))
    text = json.dumps(ordered, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + size:]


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

    Returns ``(model, config)``: the :class:`~fastv2c.nn.model.FastV2CNet` in eval mode on ``device``,
    and the config dict with at least :data:`CONFIG_KEYS` (grid, cube_mm, margin, joints, head,
    intrinsics (dict fx, fy, cx, cy, width, height), ref_source, test_subject, augment (dict of
    ranges or None), seed).
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a model file (a .safetensors or .pt)")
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
        model.load_state_dict(upgrade_state_dict(tensors, int(config.get("layout", 1))))
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit FastV2CNet(grid={config['grid']}, head={config['head']!r}): {exc}") from None
    return model.to(device).eval(), config
