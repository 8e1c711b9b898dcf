"""`fastv2c train` under torchrun: 2 CPU processes with gloo end with identical weights and resume exactly."""

import json
import os
import subprocess
import socket
import sys

import pytest
import torch

from fastv2c.nn.weights import load_model
from fastv2c.train import distributed as dd
from fastv2c.nn.model import build_model


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(store, out, *extra, nproc=2, entry=("-m", "fastv2c")) -> subprocess.CompletedProcess:
    """torchrun of `fastv2c train` (or of ``entry``, a script taking the same arguments) on a tiny run."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), *entry, "train", str(store), "--test-subject", "2",
           "--out", str(out), "--grid", "16", "--epochs", "1", "--batch-size", "2", "--threads", "1",
           "--eval-frames", "0", "--no-progress", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # No timeout: the run takes tens of seconds idle and minutes on a loaded machine; a hang fails CI by its limit.
    return subprocess.run(cmd, capture_output=True, text=True, env=env)


def torchrun(store, out, *extra, nproc=2):
    proc = launch(store, out, *extra, nproc=nproc)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_gloo_ranks_end_identical_and_resume_exactly(tmp_path, tiny_store):
    log = torchrun(tiny_store, tmp_path / "straight", "--max-steps", "4")
    start, final = log[0], log[-1]
    assert start["world_size"] == 2 and final["event"] == "final" and final["step"] == 4
    # Both processes computed their own digests: the parameters agree bit for bit (DDP averaged the gradients).
    assert len(final["param_digests"]) == 2 and final["param_digests"][0] == final["param_digests"][1]
    assert final["digests"][0] == final["digests"][1]
    model, config = load_model(tmp_path / "straight" / "model.safetensors")
    assert dd.state_digest(model) == final["digests"][0]
    assert config["test_subject"] == 2 and config["train"]["batch_size"] == 2
    torch.manual_seed(config["seed"])
    assert dd.parameter_digest(build_model(config)) != final["param_digests"][0]  # training moved the weights

    # 2 steps, stop, resume for 2 more: the same weights as 4 straight (each rank's dropout RNG restored).
    torchrun(tiny_store, tmp_path / "halves", "--max-steps", "2", "--checkpoint-every", "2")
    log = torchrun(tiny_store, tmp_path / "halves", "--max-steps", "4", "--checkpoint-every", "2", "--resume")
    assert log[-1]["step"] == 4
    assert log[-1]["param_digests"] == final["param_digests"]
    assert log[-1]["digests"] == final["digests"]


def test_setup_outside_torchrun_is_one_process(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    info = dd.setup("cpu")
    assert (info.rank, info.world_size, info.is_main, info.distributed) == (0, 1, True, False)
    assert dd.all_gather_object(5) == [5]
    dd.teardown()
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        dd.setup("cpu")


def test_two_gloo_ranks_with_the_gather_block(tmp_path, tiny_store):
    """--gather-block under DDP: every parameter gets a gradient (the conv biases an exact zero), ranks agree."""
    final = torchrun(tiny_store, tmp_path / "gather", "--max-steps", "3", "--gather-block")[-1]
    assert final["event"] == "final" and final["step"] == 3
    assert final["param_digests"][0] == final["param_digests"][1]


def test_two_gloo_ranks_with_the_fast_gpu_step_on_the_cpu(tmp_path, tiny_store):
    """What `--fast` runs on a GPU, here on 2 CPU ranks: torch.compile of a gather-block network under DDP
    (bf16 autocast where the CPU has bf16 instructions); the run finishes and the ranks agree."""
    final = torchrun(tiny_store, tmp_path / "fast", "--max-steps", "3", "--fast", "--compile", "--gather-block",
                     "--batch-size", "2", "--voxelize", "loader", "--workers", "0")[-1]
    assert final["event"] == "final" and final["step"] == 3
    assert final["param_digests"][0] == final["param_digests"][1]
    model, config = load_model(tmp_path / "fast" / "model.safetensors")
    assert config["train"]["compile"] and config["train"]["gather_block"] and config["train"]["profile"] == "fast"


@pytest.mark.parametrize("compiled,failing", [(False, False), (True, False), (False, True)],
                         ids=["eager", "compiled", "failing-step"])
def test_train_lets_go_of_ddp_before_the_process_group(tmp_path, tiny_store, monkeypatch, compiled, failing):
    """A DDP reducer freed after destroy_process_group destroys the group itself, joining gloo's threads
    with the GIL held; a gloo thread dropping a finished barrier's tensors then waits for the GIL and
    `fastv2c train` hangs at exit. train() must let go of every DDP
    wrapper (inside torch.compile's too, and when a step fails inside DDP's forward, whose frame holds
    the wrapper) before the group is destroyed; a failed rank leaves without a barrier. One real gloo rank."""
    import weakref

    import torch.distributed as dist
    from torch import nn

    from fastv2c.train.config import TrainConfig
    from fastv2c.train.trainer import train

    wrappers = []

    class Recorded(nn.parallel.DistributedDataParallel):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            wrappers.append(weakref.ref(self))

        def forward(self, *args, **kwargs):
            if failing:
                events.append("failed")
                raise MemoryError("out of memory in the step")
            return super().forward(*args, **kwargs)

    alive_at_destroy, events = [], []
    destroy, barrier = dist.destroy_process_group, dist.barrier

    def recording_destroy(*args, **kwargs):
        alive_at_destroy.append(sum(ref() is not None for ref in wrappers))
        events.append("destroy")
        destroy(*args, **kwargs)

    def recording_barrier(*args, **kwargs):
        events.append("barrier")
        return barrier(*args, **kwargs)

    monkeypatch.setattr(nn.parallel, "DistributedDataParallel", Recorded)
    monkeypatch.setattr(dist, "destroy_process_group", recording_destroy)
    monkeypatch.setattr(dist, "barrier", recording_barrier)
    # DistInfo says two ranks so that the trainer wraps DDP; the group has the one real rank.
    monkeypatch.setattr(dd, "setup", lambda device="auto", backend=None: dd.DistInfo(0, 2, 0, torch.device("cpu")))
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1)
    try:
        cfg = TrainConfig(store=tiny_store, test_subject=2, out=tmp_path / "run", grid=16, epochs=1, batch_size=2,
                          max_steps=2, threads=1, eval_frames=0, progress=False, compile=compiled)
        if failing:
            with pytest.raises(MemoryError, match="out of memory"):
                train(cfg)
        else:
            assert train(cfg).steps == 2
    finally:
        if dist.is_initialized():
            destroy()
    assert len(wrappers) == 1 and alive_at_destroy == [0]
    # A failed rank leaves without a barrier: the others may be in another collective (torchrun stops them).
    assert events[-2:] == (["failed", "destroy"] if failing else ["barrier", "destroy"])


def test_a_rank_that_fails_mid_run_ends_the_run(tmp_path, tiny_store):
    """Rank 1 fails in its third step while rank 0 goes on into DDP's gradient exchange: rank 1 must
    leave the group without a barrier (one would be matched against rank 0's exchange and wait), so
    that rank 0's collective fails and torchrun ends the run with rank 1's error, instead of hanging."""
    script = tmp_path / "failing_rank.py"
    script.write_text(
        "import os, sys\n"
        "from fastv2c.train import trainer\n"
        "step = trainer.Trainer.train_step\n"
        "def failing(self, batch):\n"
        "    if os.environ['RANK'] == '1' and self.step == 2:\n"
        "        print('rank 1 fails now', flush=True)\n"
        "        raise MemoryError('rank 1 ran out of memory in its step')\n"
        "    return step(self, batch)\n"
        "trainer.Trainer.train_step = failing\n"
        "from fastv2c.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n")
    proc = launch(tiny_store, tmp_path / "run", "--max-steps", "6", entry=(str(script),))
    # (the marker is printed before the raise: torchrun may stop rank 1 before its traceback is out)
    assert proc.returncode != 0 and "rank 1 fails now" in proc.stdout + proc.stderr
