"""DistributedDataParallel set-up and teardown under ``torchrun`` (any number of GPUs; gloo on the CPU).

Outside torchrun (no ``WORLD_SIZE`` in the environment) everything degrades to one process:
:func:`setup` returns rank 0 of 1 and the helpers are no-ops.
"""

from __future__ import annotations

import gc
import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits: global rank, world size, local rank and its device."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {value!r}") from None


def resolve_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"``: this rank's CUDA device when present, else the CPU; otherwise ``torch.device(device)``."""
    if device == "auto":
        return torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} asked for CUDA, but no CUDA device is available")
        if dev.index is None:
            dev = torch.device("cuda", local_rank)
    return dev


def setup(device: str = "auto", backend: str | None = None) -> DistInfo:
    """Join the process group torchrun describes (``nccl`` on CUDA, ``gloo`` on the CPU), pin the GPU."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local = _env_int("LOCAL_RANK", 0)
    dev = resolve_device(device, local)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        backend = backend or ("nccl" if dev.type == "cuda" else "gloo")
        kwargs = {"device_id": dev} if backend == "nccl" else {}
        dist.init_process_group(backend=backend, **kwargs)
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)


def teardown(wait: bool = True) -> None:
    """Leave the process group (safe to call when none was joined); with ``wait``, after a barrier.

    A rank that failed passes ``wait=False``: the others may be inside another collective, which a
    barrier would be matched against; leaving at once lets torchrun see the failure and stop them.
    Whatever still holds the group from a reference cycle (a DDP wrapper's reducer) is collected
    first, while the group lives: freed later, it would destroy the group with the GIL held (see
    :meth:`fastv2c.train.trainer.Trainer.close`).
    """
    if dist.is_available() and dist.is_initialized():
        gc.collect()
        try:
            if wait:
                dist.barrier()
        finally:  # a barrier that fails (a peer gone) still leaves the group
            dist.destroy_process_group()


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def broadcast_buffers(module: torch.nn.Module, src: int = 0) -> None:
    """Copy BatchNorm running statistics (all buffers) from rank ``src`` to every rank."""
    if dist.is_available() and dist.is_initialized():
        for buf in module.buffers():
            dist.broadcast(buf.data, src)


def all_gather_object(obj):
    """``[obj of rank 0, obj of rank 1, ...]``; ``[obj]`` outside a process group."""
    if dist.is_available() and dist.is_initialized():
        out = [None] * dist.get_world_size()
        dist.all_gather_object(out, obj)
        return out
    return [obj]


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of a tensor over ranks (a copy; the input is left alone)."""
    values = values.detach().clone()
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(values)
        values /= dist.get_world_size()
    return values


def state_digest(module: torch.nn.Module) -> str:
    """SHA-256 over the state_dict's names and bytes: equal digests mean bit-identical weights."""
    return tensor_digest(module.state_dict())


def parameter_digest(module: torch.nn.Module) -> str:
    """SHA-256 of the trainable parameters only (no BatchNorm running statistics)."""
    return tensor_digest(dict(module.named_parameters()))


def tensor_digest(tensors: dict) -> str:
    """SHA-256 over sorted names and the raw bytes of each tensor."""
    h = hashlib.sha256()
    for name, tensor in sorted(tensors.items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes()
                 if tensor.numel() else b"")
    return h.hexdigest()
