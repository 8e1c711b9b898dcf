"""A small network's training step (forward, MSE loss, backward, Adam) replayed from a CUDA graph.

LocalizationNet's step at batch 64 is a few dozen small kernels: launched one by one from Python
the host is the bottleneck, so the step is recorded once and replayed. The math is the eager
step's; dropout draws fresh numbers at every replay (CUDA graphs advance the generator's offset).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

#: Eager steps before the capture (real training steps: cuDNN and the allocator settle first).
WARMUP_STEPS = 3


def train_step(model: nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """One eager step: the MSE of ``model(x)`` against ``y``, backward, ``opt.step()``; the loss (detached)."""
    opt.zero_grad(set_to_none=True)
    loss = nn.functional.mse_loss(model(x), y)
    loss.backward()
    opt.step()
    return loss.detach()


class GraphedStep:
    """``step(x, y)`` -> the step's loss (a device tensor), for batches of one fixed shape.

    The first :data:`WARMUP_STEPS` calls train eagerly on a side stream, the next one captures the
    step and every later call copies its batch into the graph's inputs and replays it. A batch of
    another shape (an epoch's last, partial one) trains eagerly. If the capture fails, a warning
    says so and every step stays eager. ``opt`` must be built with ``capturable=True``.

    The graph holds what the step was at its capture: the learning rate (a scheduler that changes
    it later has no effect on replays) and the gradients' buffers (after the capture ``p.grad`` is
    not where the replayed gradients go: read the weights, not the gradients). The returned loss of
    a replay is the graph's own tensor, overwritten by the next step.
    """

    def __init__(self, model: nn.Module, opt: torch.optim.Optimizer):
        self.model, self.opt = model, opt
        self.graph = None
        self.failed = False
        self._steps = 0
        self._x = self._y = self._loss = None
        self._stream = None

    def __call__(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if self.failed or (self._x is not None and (x.shape != self._x.shape or y.shape != self._y.shape)):
            return train_step(self.model, self.opt, x, y)
        if self._x is None:
            self._x, self._y = x.clone(), y.clone()
            self._stream = torch.cuda.Stream(x.device)
        self._x.copy_(x)
        self._y.copy_(y)
        if self.graph is None and self._steps >= WARMUP_STEPS:
            self._capture()
        if self.graph is not None:
            self.graph.replay()
            return self._loss.detach()
        self._steps += 1
        current = torch.cuda.current_stream(x.device)
        self._stream.wait_stream(current)
        with torch.cuda.stream(self._stream):
            loss = train_step(self.model, self.opt, self._x, self._y)
        current.wait_stream(self._stream)
        return loss

    def _capture(self) -> None:
        graph = torch.cuda.CUDAGraph()
        self.opt.zero_grad(set_to_none=True)  # the captured backward then writes the gradients afresh
        try:
            with torch.cuda.graph(graph, stream=self._stream):
                loss = nn.functional.mse_loss(self.model(self._x), self._y)
                loss.backward()
                self.opt.step()
        except Exception as exc:  # a step the graph cannot hold: train eagerly, and say so
            warnings.warn(f"CUDA graph capture of the training step failed ({type(exc).__name__}: {exc}); "
                          "training eagerly", stacklevel=3)
            torch.cuda.synchronize(self._x.device)
            self.failed = True
            self.opt.zero_grad(set_to_none=True)
            return
        self.graph, self._loss = graph, loss
