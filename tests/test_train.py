"""Training: the loss falls and the mm error drops, exact resume, checkpoints, the target/voxel contract."""

import json
import math
import warnings

import numpy as np
import pytest
import torch

from fastv2c.nn.model import FastV2CNet
from fastv2c.nn.weights import CONFIG_KEYS, load_checkpoint, load_model
from fastv2c.voxel import reference as ref
from fastv2c.spec import PAPER_AUGMENTATION, VoxelGrid, augmentation_params
from fastv2c.cli.train import config_from_args
from fastv2c.testing import as_layout_1
from fastv2c.train.config import TrainConfig, fast_profile
from fastv2c.train.trainer import StepVoxelizer, Trainer
from train_helpers import TinyBatches, TinyHands

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def hands():
    return TinyHands(40, seed=3)


def make_trainer(tmp_path, hands, *, grid=16, train=range(24), test=range(24, 40), augment=PAPER_AUGMENTATION,
                 voxelize="loader", **kw):
    g = VoxelGrid(grid=grid)
    mode = "none" if voxelize == "step" else "cpu"
    batch_size = kw.pop("batch_size", 4)
    tr = TinyBatches(hands, np.array(list(train)), batch_size, seed=kw.get("seed", 0), augment=augment,
                     grid=g, voxelize=mode)
    ev = TinyBatches(hands, np.array(list(test)), 8, augment=None, grid=g, voxelize=mode, shuffle=False, drop_last=False)
    cfg = TrainConfig(store="in-memory", test_subject=0, out=str(tmp_path), grid=grid, augment=augment,
                      voxelize=voxelize, progress=False, batch_size=batch_size, **kw)
    return Trainer(cfg, tr, ev)


def test_loss_falls_and_mm_error_drops(tmp_path, hands):
    trainer = make_trainer(tmp_path, hands, grid=24, augment=None, epochs=6, lr=1e-3, log_every=6)
    result = trainer.run()
    losses = np.array([l for _, l in result.losses])
    assert result.steps == 36 and losses.size == 36
    first, last = losses[:6].mean(), losses[-6:].mean()
    mm = [m for _, m in result.eval_mm]
    print(f"loss {first:.4f} -> {last:.4f}; held-out mean joint error by epoch (mm): {[round(m, 1) for m in mm]}")
    assert last < 0.8 * first
    assert len(mm) == 6 and mm[-1] < 0.85 * mm[0]
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert steps and all(r["frames_per_s"] > 0 and math.isfinite(r["loss"]) for r in steps)
    # Each record's wait for the loader is part of its window: frames / frames_per_s seconds.
    window_s = [6 * 4 / r["frames_per_s"] for r in steps]
    assert all(0 <= r["data_wait_s"] <= w for r, w in zip(steps, window_s)), [r["data_wait_s"] for r in steps]
    assert all(r["data_wait_s"] > 0 for r in steps), "the batches are made in this process: the loop waits for each"
    # The first step's wait for data and its own time (compiling, on a GPU) are in the first record, once.
    timed = [r for r in steps if "first_step_s" in r]
    assert [r["step"] for r in timed] == [6] and timed[0]["first_batch_s"] >= 0 and timed[0]["first_step_s"] > 0
    assert [r["eval_mm"] for r in records if r.get("event") == "epoch_end"] == pytest.approx(mm)
    assert records[-1]["event"] == "final" and records[-1]["ranks_agree"]
    pos = load_checkpoint(tmp_path / "checkpoint.pt")["position"]  # written at the last epoch end
    assert (pos["step"], pos["epoch"], pos["batch"]) == (36, 6, 0)


def _state(trainer):
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_resume_continues_exactly(tmp_path, hands):
    # 12 training frames / batch 4 = 3 steps an epoch: the stop at step 4 is mid-epoch 1, with dropout active.
    kw = dict(train=range(12), epochs=3, checkpoint_every=4, max_steps=8, lr=1e-3)
    straight = make_trainer(tmp_path / "a", hands, **kw)
    straight.run()
    first = make_trainer(tmp_path / "b", hands, **dict(kw, max_steps=4))
    first.run()
    state = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    pos = state["position"]
    assert (pos["step"], pos["epoch"], pos["batch"]) == (4, 1, 1)
    assert {"model", "optimizer", "scaler", "scheduler", "rng", "config"} <= set(state)
    assert {"torch", "cuda", "numpy", "python", "step"} <= set(state["rng"][0]) and len(state["optimizer"]["state"])
    resumed = make_trainer(tmp_path / "b", hands, **dict(kw, resume=True))
    assert resumed.step == 0  # a fresh model until run() restores the checkpoint
    result = resumed.run()
    assert result.steps == 8
    a, b = _state(straight), _state(resumed)
    for name in a:
        assert torch.allclose(a[name].float(), b[name].float(), rtol=1e-6, atol=1e-7), name
    # Not trivially equal: the run moved the weights and the first half alone differs.
    init = make_trainer(tmp_path / "c", hands, **kw).model.state_dict()
    assert not torch.allclose(init["head.0.weight"], a["head.0.weight"])
    assert not torch.allclose(first.model.state_dict()["head.0.weight"], a["head.0.weight"])
    sa = straight.optimizer.state_dict()["state"]
    sb = resumed.optimizer.state_dict()["state"]
    assert all(torch.allclose(sa[k]["exp_avg"], sb[k]["exp_avg"], rtol=1e-6, atol=1e-9) for k in sa)
    # the log holds each step once
    steps = [json.loads(l).get("step") for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
             if "loss" in json.loads(l)]
    assert steps == sorted(set(steps)) and steps[-1] == 8


def test_resume_of_a_0_1_0_checkpoint_continues_exactly(tmp_path, hands):
    """A checkpoint written before the network's parts had names (layout 1, no "layout" in its config)
    resumes through the key map to the same weights as an uninterrupted run."""
    kw = dict(train=range(12), epochs=3, checkpoint_every=4, max_steps=8, lr=1e-3)
    straight = make_trainer(tmp_path / "a", hands, **kw)
    straight.run()
    make_trainer(tmp_path / "b", hands, **dict(kw, max_steps=4)).run()
    path = tmp_path / "b" / "checkpoint.pt"
    state = load_checkpoint(path)
    state["model"] = as_layout_1(state["model"])
    del state["config"]["layout"]
    torch.save(state, path)
    assert any(k.startswith("features.26.") for k in load_checkpoint(path)["model"])
    resumed = make_trainer(tmp_path / "b", hands, **dict(kw, resume=True))
    assert resumed.run().steps == 8
    a, b = _state(straight), _state(resumed)
    for name in a:
        assert torch.allclose(a[name].float(), b[name].float(), rtol=1e-6, atol=1e-7), name


@pytest.mark.parametrize("native", [True, False])
def test_bf16_autocast_on_the_cpu_where_it_is_native(tmp_path, hands, native, monkeypatch, capsys):
    """amp='bf16' on a CPU: bf16 autocast where the CPU has bf16 instructions, else float32 (said by a
    warning); either way the run trains and resumes exactly. Grids below 24 train in float32 (said too)."""
    import fastv2c.runtime.predictor as inference
    import fastv2c.train.config as train_module
    from fastv2c.cli.train import error_text
    from fastv2c.train.config import amp_dtype
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: native)
    monkeypatch.setattr(train_module, "_AMP_NOTED", set())  # the note is once a process
    cpu = torch.device("cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bf16 on a CPU without bf16 instructions warns too
        assert amp_dtype("bf16", cpu) == (torch.bfloat16 if native else None) and amp_dtype("none", cpu) is None
    with pytest.warns(UserWarning, match=r"amp='fp16' on cpu: float32 instead \(fp16 autocast is for CUDA\)"):
        assert amp_dtype("fp16", cpu) is None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert amp_dtype("bf16", cpu, 16) is None and amp_dtype("bf16", cpu, 24) == amp_dtype("bf16", cpu)
    assert any("grid 16 < 24" in str(w.message) for w in caught) == native
    assert capsys.readouterr().err == ""  # through warnings, not printed
    kw = dict(train=range(12), epochs=2, checkpoint_every=3, max_steps=6, lr=1e-3, amp="bf16", eval_frames=0,
              grid=24)
    straight = make_trainer(tmp_path / "a", hands, **kw)
    assert straight.amp_dtype == (torch.bfloat16 if native else None)
    straight.run()
    assert all(math.isfinite(l) for _, l in straight.result.losses)
    make_trainer(tmp_path / "b", hands, **dict(kw, max_steps=3)).run()
    resumed = make_trainer(tmp_path / "b", hands, **dict(kw, resume=True))
    resumed.run()
    a, b = _state(straight), _state(resumed)
    for name in a:
        assert torch.allclose(a[name].float(), b[name].float(), rtol=1e-6, atol=1e-7), name
    # The same --amp on a CPU of the other kind would change the precision mid-run: refused, with the fix.
    monkeypatch.setattr(inference, "cpu_has_bf16", lambda: not native)
    with pytest.raises(ValueError, match="amp='none'" if not native else "amp='bf16'") as exc:
        make_trainer(tmp_path / "b", hands, **dict(kw, max_steps=7, resume=True)).run()
    assert ("--amp none" if not native else "--amp bf16") in error_text(exc.value)
    assert "or --allow-change amp to accept the change" in error_text(exc.value)


def test_resume_refuses_a_different_run(tmp_path, hands):
    from fastv2c.cli.train import error_text
    make_trainer(tmp_path, hands, train=range(8), epochs=1, max_steps=2, checkpoint_every=1).run()
    with pytest.raises(ValueError, match="grid"):
        make_trainer(tmp_path, hands, grid=24, train=range(8), epochs=1, resume=True).run()
    with pytest.raises(ValueError, match="dropout"):  # the run's first steps used another dropout
        make_trainer(tmp_path, hands, dropout=0.0, train=range(8), epochs=1, resume=True).run()
    with pytest.raises(ValueError, match="gather_block=False") as exc:  # --fast on a GPU now gathers by default
        make_trainer(tmp_path, hands, gather_block=True, train=range(8), epochs=1, resume=True).run()
    assert "--no-gather-block" in error_text(exc.value)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        make_trainer(tmp_path / "empty", hands, train=range(8), epochs=1, resume=True).run()


# ---- --resume with a changed config (issue 14, item 6) -------------------------------------------

def _half_run(tmp_path, hands, **kw):
    """A run stopped at step 4 (12 frames / batch 4: mid-epoch 1), its checkpoint in ``tmp_path``."""
    base = dict(dict(train=range(12), epochs=3, checkpoint_every=4, eval_frames=0), **kw)
    make_trainer(tmp_path, hands, **dict(base, max_steps=4)).run()
    return base


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory, hands):
    """``(folder, settings)`` of one run stopped at step 4, shared by the tests whose resume is refused
    (a refused resume writes nothing)."""
    folder = tmp_path_factory.mktemp("stopped_run")
    return folder, _half_run(folder, hands)


def _records(folder):
    return [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("change, flag", [
    (dict(lr=1e-3), "--lr 0.0003"), (dict(batch_size=2), "--batch-size 4"), (dict(schedule="cosine"), "--schedule constant"),
    (dict(warmup_steps=5), "--warmup-steps 0"), (dict(dropout=0.0), "--dropout 0.5"),
    (dict(augment=None), "--scale-range 0.7 1.2 --rotation-deg -40.0 40.0 --translation-vox -7.0 7.0"),
    (dict(voxelize="step"), "--voxelize loader"), (dict(channels_last=True), "--no-channels-last"),
    (dict(ref_source="loc-fold0"), "--refs com"), (dict(amp="bf16"), "--amp none"),
])
def test_resume_refuses_a_changed_setting_naming_the_flag(stopped_run, hands, change, flag):
    """Before: a changed --lr or --batch-size resumed without a word. Now every setting that alters the run is
    refused, naming the flag that continues it exactly and the --allow-change that accepts it (the library
    names the arguments; `fastv2c train` the flags)."""
    from fastv2c.cli.train import error_text
    from fastv2c.train.config import ResumeMismatch
    folder, base = stopped_run
    with pytest.raises(ResumeMismatch, match="^resume: ") as exc:
        make_trainer(folder, hands, **dict(base, resume=True, **change)).run()
    message, name = str(exc.value), next(iter(change))
    assert f"or allow_change={name!r} to accept" in message and "--" not in message.replace(str(folder), ""), message
    flags = error_text(exc.value)
    assert flags.startswith("--resume: ") and f"{flag} to continue" in flags and f"--allow-change {name}" in flags, flags
    assert [c.field for c in exc.value.changes] == [name]


def test_resume_refuses_another_first_convolution_for_the_gather_block(tmp_path, hands):
    """A gather-block run that began with conv1 as F.conv3d (as every run before gather_first did) is
    not resumed with the matmul form (``--fast``'s choice on a GPU) unless told: the flag that continues it named."""
    from fastv2c.cli.train import error_text
    from fastv2c.train.config import ResumeMismatch
    base = _half_run(tmp_path, hands, gather_block=True)
    with pytest.raises(ResumeMismatch) as exc:
        make_trainer(tmp_path, hands, **dict(base, resume=True, gather_first="matmul")).run()
    assert [c.field for c in exc.value.changes] == ["gather_first"]
    flags = error_text(exc.value)
    assert "--gather-first conv to continue" in flags and "--allow-change gather_first" in flags, flags
    resumed = make_trainer(tmp_path, hands, **dict(base, resume=True, gather_first="matmul",
                                                   allow_change=("gather_first",)))
    assert resumed.model.stem.first == "matmul"
    resumed.run()


def test_resume_never_changes_what_makes_the_run(stopped_run, hands):
    """Grid, seed and test subject are the run itself: refused even when named in allow_change."""
    from fastv2c.cli.train import error_text
    from fastv2c.train.config import RESUME_FIXED, ResumeMismatch
    folder, base = stopped_run
    with pytest.raises(ResumeMismatch, match="the checkpoint's values to continue it, or train a new run") as exc:
        make_trainer(folder, hands, **dict(base, resume=True, seed=1, lr=1e-3, allow_change=("lr",))).run()
    assert "--seed 0 to continue it, or train a new run in another --out." in error_text(exc.value)
    for name in ("seed", "grid", "test_subject"):
        assert name in RESUME_FIXED
        with pytest.raises(ValueError, match=f"{name} cannot change on resume"):
            TrainConfig(store="s", test_subject=0, allow_change=(name,))
    with pytest.raises(ValueError, match="unknown field 'speed'"):
        TrainConfig(store="s", test_subject=0, allow_change="speed")


def test_resume_takes_speed_and_logging_settings_freely(tmp_path, hands):
    """RESUME_FREE settings (workers, logging, checkpoints, evaluation, device) change without a word and the
    resumed run still ends where an uninterrupted one does."""
    base = dict(train=range(12), epochs=3, checkpoint_every=4, eval_frames=0, lr=1e-3)
    straight = make_trainer(tmp_path / "a", hands, **dict(base, max_steps=8))
    straight.run()
    _half_run(tmp_path / "b", hands, lr=1e-3)
    # (threads is not among them: torch's CPU reductions round by the thread count; tests/test_store_verify.py)
    free = dict(num_workers=2, pin_memory=True, log_every=3, checkpoint_every=5, eval_frames=4, device="cpu",
                max_steps=8, verify=False)
    resumed = make_trainer(tmp_path / "b", hands, **dict(base, resume=True, **free))
    assert resumed.run().steps == 8
    a, b = _state(straight), _state(resumed)
    for name in a:
        assert torch.allclose(a[name].float(), b[name].float(), rtol=1e-6, atol=1e-7), name
    assert not any(r.get("event") == "config_change" for r in _records(tmp_path / "b"))
    assert "changes" not in load_checkpoint(tmp_path / "b" / "checkpoint.pt")["config"]


def test_an_accepted_lr_change_is_applied_and_recorded(tmp_path, hands):
    """Before: the saved config said 1e-3 while the optimizer kept 3e-4. Now --allow-change lr trains at the
    new LR and records the change in the checkpoint's config, the final weights' config and the log."""
    base = _half_run(tmp_path, hands, log_every=1)
    resumed = make_trainer(tmp_path, hands, **dict(base, resume=True, lr=1e-3, allow_change=("lr",), max_steps=6))
    resumed.run()
    assert [g["lr"] for g in resumed.optimizer.param_groups] == [1e-3]
    records = _records(tmp_path)
    change = {"step": 4, "field": "lr", "was": 3e-4, "now": 1e-3}
    assert [r["changes"] for r in records if r.get("event") == "config_change"] == [[change]]
    assert [r["lr"] for r in records if "loss" in r and r["step"] > 4] == pytest.approx([1e-3] * 2)
    saved = load_checkpoint(tmp_path / "checkpoint.pt")["config"]
    assert saved["train"]["lr"] == 1e-3 and saved["changes"] == [change]
    assert load_model(tmp_path / "model.safetensors")[1]["changes"] == [change]
    # A later resume keeps the history and takes the new LR as the run's own.
    again = make_trainer(tmp_path, hands, **dict(base, resume=True, lr=1e-3, max_steps=7))
    again.run()
    assert load_checkpoint(tmp_path / "checkpoint.pt")["config"]["changes"] == [change]


def test_an_accepted_batch_size_change_keeps_the_position_in_frames(tmp_path, hands):
    """Step 2 of batch 4 is 8 frames into the epoch: with batch 8 the run goes on at batch 1 (frame 8)."""
    base = dict(train=range(16), epochs=2, checkpoint_every=2, eval_frames=0)
    make_trainer(tmp_path, hands, **dict(base, max_steps=2)).run()
    with pytest.raises(ValueError, match="trained with batch_size=4; this run asks for batch_size=8"):
        make_trainer(tmp_path, hands, **dict(base, batch_size=8, resume=True)).run()
    resumed = make_trainer(tmp_path, hands, **dict(base, batch_size=8, resume=True, allow_change=("batch_size",),
                                                   max_steps=3))
    resumed.restore()
    assert (resumed.step, resumed.epoch, resumed.batch, resumed.steps_per_epoch) == (2, 0, 1, 2)
    assert resumed.run().steps == 3  # the last batch of epoch 0
    # The new batch size is now the run's own; a later resume still runs every epoch to its end.
    result = make_trainer(tmp_path, hands, **dict(base, batch_size=8, resume=True)).run()
    assert (result.steps, result.epoch) == (5, 2)


def test_resume_refuses_a_store_with_another_epoch_length(stopped_run, hands):
    folder, base = stopped_run
    with pytest.raises(ValueError, match="had 3 batches an epoch, this run's data has 2"):
        make_trainer(folder, hands, **dict(base, resume=True, train=range(8))).run()


def test_more_epochs_extend_a_constant_schedule_run_exactly(tmp_path, hands):
    """--epochs is the run's length: under a constant schedule the steps taken are those of the longer run, so a
    larger --epochs continues it (recorded); under cosine it would bend the LR of the steps to come: refused."""
    base = dict(train=range(12), checkpoint_every=3, eval_frames=0, lr=1e-3)
    straight = make_trainer(tmp_path / "a", hands, **dict(base, epochs=2))
    straight.run()
    short = make_trainer(tmp_path / "b", hands, **dict(base, epochs=1)).run()
    assert short.steps == 3
    longer = make_trainer(tmp_path / "b", hands, **dict(base, epochs=2, resume=True))
    assert longer.run().steps == 6
    a, b = _state(straight), _state(longer)
    for name in a:
        assert torch.allclose(a[name].float(), b[name].float(), rtol=1e-6, atol=1e-7), name
    assert [r["changes"] for r in _records(tmp_path / "b") if r.get("event") == "config_change"] == \
        [[{"step": 3, "field": "epochs", "was": 1, "now": 2}]]
    make_trainer(tmp_path / "c", hands, **dict(base, epochs=1, schedule="cosine")).run()
    with pytest.raises(ValueError, match="trained with epochs=1; .* or allow_change='epochs' to accept") as exc:
        make_trainer(tmp_path / "c", hands, **dict(base, epochs=2, schedule="cosine", resume=True)).run()
    from fastv2c.cli.train import error_text
    assert "--epochs 1 to continue it exactly, or --allow-change epochs" in error_text(exc.value)
    cosine = make_trainer(tmp_path / "c", hands, **dict(base, epochs=2, schedule="cosine", resume=True,
                                                        allow_change=("epochs",)))
    assert cosine.run().steps == 6


def test_resuming_a_finished_run_says_so(tmp_path, hands):
    """Before: "trained 6 steps ..., last loss nan". Now: already finished at step N; nothing to do."""
    from fastv2c.cli.train import summary_line
    base = dict(train=range(12), epochs=1, checkpoint_every=3, eval_frames=0)
    first = make_trainer(tmp_path, hands, **base)
    assert not first.run().finished and summary_line(first.result, first.cfg).startswith("trained 3 steps to step 3 (")
    written = {name: (tmp_path / name).read_bytes() for name in ("metrics.jsonl", "model.safetensors", "checkpoint.pt")}
    again = make_trainer(tmp_path, hands, **dict(base, resume=True))
    assert again.run().finished and again.result.losses == [] and again.result.steps == 3
    line = summary_line(again.result, again.cfg)
    assert line.startswith("already finished at step 3") and "nothing to do" in line and "nan" not in line
    assert "a larger --epochs continues it" in line
    assert all((tmp_path / name).read_bytes() == data for name, data in written.items())  # nothing to do: nothing written
    stopped = make_trainer(tmp_path, hands, **dict(base, resume=True, epochs=2, max_steps=3))
    assert "a larger --max-steps continues it" in summary_line(stopped.run(), stopped.cfg)


def test_cli_resume_with_a_changed_lr_names_the_flags(tmp_path, tiny_store, capsys):
    from fastv2c.cli import main
    common = [str(tiny_store), "--test-subject", "2", "--out", str(tmp_path), "--grid", "16", "--epochs", "1",
              "--batch-size", "4", "--checkpoint-every", "2", "--eval-frames", "0", "--threads", "2", "--no-progress"]
    assert main(["train", *common, "--max-steps", "2"]) == 0
    capsys.readouterr()
    assert main(["train", *common, "--max-steps", "4", "--resume", "--lr", "1e-3", "--batch-size", "8"]) == 2
    err = capsys.readouterr().err
    assert "--batch-size 4 --lr 0.0003 to continue it exactly" in err and "--allow-change batch_size,lr" in err
    assert main(["train", *common, "--max-steps", "4", "--resume", "--lr", "1e-3", "--allow-change", "lr"]) == 0
    assert "trained 2 steps to step 4 (resumed at step 2)" in capsys.readouterr().err
    assert load_checkpoint(tmp_path / "checkpoint.pt")["config"]["changes"][0]["field"] == "lr"


def test_allow_change_flag_takes_flag_or_field_names():
    import argparse
    from fastv2c.cli.train import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    cfg = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--allow-change", "lr, batch-size,refs,--scale-range"]))
    assert cfg.allow_change == ("lr", "batch_size", "ref_source", "augment")


def test_load_model_from_pt_and_safetensors(tmp_path, hands):
    trainer = make_trainer(tmp_path, hands, train=range(8), epochs=1, head="integral", eval_frames=0)
    trainer.run()
    x = (torch.rand(2, 1, 16, 16, 16) > 0.9).float()
    outs = []
    for name in ("checkpoint.pt", "model.safetensors"):
        model, config = load_model(tmp_path / name)
        assert not model.training and config["head"] == "integral" and config["grid"] == 16
        for key in CONFIG_KEYS:
            assert key in config
        assert config["intrinsics"]["fx"] == pytest.approx(241.42) and config["augment"]["scale"] == [0.7, 1.2]
        with torch.no_grad():
            outs.append(model(x))
    trainer.model.eval()
    with torch.no_grad():
        assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], trainer.model(x))


def test_bad_checkpoint_files(tmp_path, hands):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    make_trainer(tmp_path, hands, train=range(8), epochs=1, eval_frames=0).run()
    data = (tmp_path / "checkpoint.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        load_model(tmp_path / "cut.pt")
    st = (tmp_path / "model.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(st[: len(st) // 2])
    with pytest.raises(ValueError, match="truncated"):
        load_model(tmp_path / "cut.safetensors")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a fastv2c checkpoint"):
        load_model(tmp_path / "other.pt")
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files behind


def test_target_and_voxel_transform_agree():
    """A joint placed as a single depth pixel lands in the voxel its training target points into."""
    rng = np.random.default_rng(7)
    g = VoxelGrid(grid=24)
    n = 64
    u = rng.integers(60, 260, n)
    v = rng.integers(40, 200, n)
    d = rng.integers(250, 450, n).astype(np.float32)
    boxes = np.stack([u, v, u + 1, v + 1], axis=1)
    offsets = np.arange(n + 1, dtype=np.int64)
    point = np.stack([ref.depth_to_points(d[i].reshape(1, 1), boxes[i]) for i in range(n)])  # (n, 1, 3)
    refs = point[:, 0].astype(np.float64) + rng.uniform(-40, 40, (n, 3))
    aug = augmentation_params(5, 0, np.arange(n), PAPER_AUGMENTATION)
    vox = ref.voxelize_depth(d, boxes, offsets, refs, aug, grid=g)
    target = ref.joints_to_target(point.astype(np.float64), refs, aug, grid=g)[:, 0]
    cell = np.floor(target * 12 + 12).astype(int)
    inside = np.all((cell >= 0) & (cell < 24), axis=1)
    assert inside.sum() > 40
    for i in range(n):
        occupied = np.argwhere(vox[i, 0])
        if inside[i]:
            assert occupied.tolist() == [[cell[i, 2], cell[i, 1], cell[i, 0]]]  # (iz, iy, ix)
        else:
            assert occupied.size == 0


def test_step_voxelizer_matches_the_loader_grids(hands):
    g = VoxelGrid(grid=16)
    cpu = TinyBatches(hands, np.arange(8), 4, seed=2, augment=PAPER_AUGMENTATION, grid=g, voxelize="cpu")
    compact = TinyBatches(hands, np.arange(8), 4, seed=2, augment=PAPER_AUGMENTATION, grid=g, voxelize="none")
    vox = StepVoxelizer(g, hands_intrinsics(), torch.device("cpu"))
    for a, b in zip(cpu, compact):
        assert "voxels" not in b
        assert torch.equal(vox(b), a["voxels"])


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_step_voxelizer_warp_path_on_cpu_matches(hands, dtype):
    # The call the GPU step makes (depth tensor int32 from a uint16 store, host per-frame arrays), on Warp's CPU device.
    g = VoxelGrid(grid=16)
    batch = next(iter(TinyBatches(hands, np.arange(8), 8, seed=1, augment=PAPER_AUGMENTATION, grid=g, voxelize="cpu")))
    compact = dict(batch, depth=batch["depth"].round().to(torch.int32))
    x = StepVoxelizer(g, hands_intrinsics(), torch.device("cpu"), dtype, backend="warp")(compact)
    assert x.dtype == dtype and torch.equal(x.float(), batch["voxels"])


def hands_intrinsics():
    from fastv2c.spec import MSRA_INTRINSICS
    return MSRA_INTRINSICS


def test_step_voxelization_trains_like_loader_voxelization(tmp_path, hands):
    a = make_trainer(tmp_path / "a", hands, train=range(8), epochs=1, eval_frames=0)
    b = make_trainer(tmp_path / "b", hands, train=range(8), epochs=1, eval_frames=0, voxelize="step")
    a.run()
    b.run()
    for (name, x), y in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.allclose(x.float(), y.float(), rtol=1e-5, atol=1e-7), name


def test_fast_profile_and_cli_config():
    import argparse
    from fastv2c.cli.train import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    paper = config_from_args(parser.parse_args(["store", "--test-subject", "3"]))
    assert (paper.batch_size, paper.lr, paper.epochs, paper.amp, paper.voxelize) == (4, 3e-4, 3, "none", "loader")
    assert paper.out == "runs/fold3" and paper.augment == PAPER_AUGMENTATION
    fast = config_from_args(parser.parse_args(["store", "--test-subject", "3", "--fast"]))
    assert (fast.batch_size, fast.amp, fast.channels_last, fast.voxelize, fast.schedule) == (64, "bf16", True, "step", "cosine")
    assert fast.lr == pytest.approx(3e-4 * 4) and fast.pin_memory
    # --fast compiles where it pays off (a GPU), unless told otherwise.
    assert (paper.dropout, paper.compile) == (0.5, False)
    assert (fast.dropout, fast.compile) == (0.0, torch.cuda.is_available())
    on_gpu = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cuda"]))
    on_cpu = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cpu"]))
    assert on_gpu.compile is True and on_cpu.compile is False
    # The gather block on a fixed tile capacity on a GPU (compiled with the network), listed on the CPU;
    # without the block there are no tiles to fix.
    assert (on_gpu.gather_block, on_gpu.gather_tiles, on_cpu.gather_tiles) == (True, "fixed", "listed")
    # Its first convolution as a matmul on a GPU (measured faster there), F.conv3d on the CPU.
    assert (on_gpu.gather_first, on_cpu.gather_first) == ("matmul", "conv")
    dense = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cuda",
                                                "--no-gather-block"]))
    assert (dense.gather_block, dense.gather_tiles, dense.gather_first) == (False, "listed", "conv")
    small = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cuda", "--grid", "32"]))
    assert (small.gather_block, small.gather_tiles, small.gather_first) == (False, "listed", "conv")
    chosen = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--dropout", "0.5", "--no-compile",
                                                 "--device", "cuda"]))
    assert (chosen.dropout, chosen.compile) == (0.5, False)
    forced = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--compile", "--device", "cpu"]))
    assert forced.compile is True and forced.compile_mode == "default"
    graphed = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cuda",
                                                  "--compile-mode", "reduce-overhead"]))
    assert graphed.compile and graphed.compile_mode == "reduce-overhead"
    with pytest.raises(ValueError, match="compile_mode='reduce-overhead' is torch.compile's"):
        TrainConfig(store="s", test_subject=0, compile_mode="reduce-overhead")
    with pytest.raises(ValueError, match="compile_mode must be one of"):
        TrainConfig(store="s", test_subject=0, compile=True, compile_mode="max-autotune")
    mixed = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--batch-size", "16",
                                                "--no-channels-last", "--no-augment"]))
    assert mixed.batch_size == 16 and mixed.lr == pytest.approx(6e-4) and not mixed.channels_last and mixed.augment is None
    assert fast_profile(world_size=4)["lr"] == pytest.approx(3e-4 * 8)


@pytest.mark.parametrize("kwargs,match", [
    (dict(head="mlp"), "head"), (dict(amp="fp8"), "amp"), (dict(grid=20), "multiple of 8"),
    (dict(batch_size=0), "batch_size"), (dict(lr=-1.0), "lr"), (dict(voxelize="gpu"), "voxelize"),
])
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(store="s", test_subject=0, **kwargs)


def test_cli_trains_on_a_real_store_with_step_voxelization(tmp_path, tiny_store, capsys):
    from fastv2c.cli import main
    out = tmp_path / "run"
    rc = main(["train", str(tiny_store), "--test-subject", "1", "--out", str(out), "--grid", "16", "--epochs", "2",
               "--batch-size", "4", "--max-steps", "6", "--voxelize", "step", "--eval-frames", "8", "--threads", "2",
               "--checkpoint-every", "3", "--log-every", "2", "--no-progress"])
    assert rc == 0
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[0]["event"] == "start" and records[0]["config"]["train"]["voxelize"] == "step"
    assert [r["step"] for r in records if "loss" in r] == [2, 4, 6]
    assert records[-1]["event"] == "final" and records[-1]["step"] == 6
    model, config = load_model(out / "model.safetensors")
    assert config["test_subject"] == 1 and config["ref_source"] == "com" and config["grid"] == 16
    assert "weights:" in capsys.readouterr().out


def test_data_path_target_agrees_with_its_voxels(tiny_store):
    """Through the real StoreBatches: each joint's target cell, projected to a depth pixel, is occupied nearby."""
    from fastv2c.store.torch_dataset import StoreBatches
    from fastv2c.store.frame_store import FrameStore
    store = FrameStore.open(tiny_store)
    g = VoxelGrid(grid=32)
    batch = next(iter(StoreBatches(store, np.arange(8), 8, seed=4, grid=g, voxelize="cpu")))
    mine = ref.joints_to_target(batch["joints"].numpy(), batch["refs"].numpy(), batch["aug"].numpy(), grid=g)
    assert np.allclose(batch["target"].numpy(), mine, atol=1e-6)
    # MSRA joints sit about one finger radius inside the surface, so a joint's cell has occupied voxels within 3 cells.
    vox = batch["voxels"].numpy()[:, 0]
    cells = np.floor(mine * 16 + 16).astype(int)
    near = []
    for i in range(8):
        occ = np.argwhere(vox[i])[:, ::-1]  # (ix, iy, iz)
        for c in cells[i]:
            if np.all((c >= 0) & (c < 32)):
                near.append(np.abs(occ - c).max(axis=1).min() <= 3)
    assert len(near) > 100 and np.mean(near) > 0.9


def test_the_gather_front_trains_as_the_gather_block_alone(tmp_path, tiny_store, monkeypatch):
    """gather_front=True with fixed tiles: the loader counts the front's tiles too (the module's own
    count), the step asks the device for neither, and 3 steps give the gather block's losses and
    weights (the same function, summed in another order)."""
    from fastv2c.nn import gather_front_train
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.store.torch_dataset import StoreBatches, make_loader
    from fastv2c.train.distributed import DistInfo
    from fastv2c.train.trainer import open_data
    store = FrameStore.open(tiny_store)
    g = VoxelGrid(grid=32)
    batch = next(iter(StoreBatches(store, np.arange(8), 8, seed=4, grid=g, voxelize="cpu", front_tiles=2)))
    front = gather_front_train.GatherFrontTiles(2)
    assert batch["near_front_tiles"].tolist() == [int(front.tiles_needed(batch["voxels"][i:i + 1].float()))
                                                  for i in range(8)]
    with pytest.raises(ValueError, match="divisor of G / 4 = 8"):
        StoreBatches(store, np.arange(8), 8, grid=g, front_tiles=3)
    with pytest.raises(ValueError, match="gather_block=True too"):
        TrainConfig(store=str(tiny_store), test_subject=0, out=str(tmp_path / "x"), grid=32, gather_front=True)
    runs = {}
    for name, extra in (("block", {}), ("front", {"gather_front": True})):
        cfg = TrainConfig(store=str(tiny_store), test_subject=0, out=str(tmp_path / name), grid=32, batch_size=4,
                          epochs=1, max_steps=3, gather_block=True, gather_tiles="fixed", eval_frames=8,
                          progress=False, **extra)
        _, batches, evals, _ = open_data(cfg, DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu")))
        if extra:
            def counted_on_the_device(*args, **kwargs):
                raise AssertionError("the step counted the front's tiles on the device")
            monkeypatch.setattr(gather_front_train.GatherFrontTiles, "tiles_needed", counted_on_the_device)
        trainer = Trainer(cfg, batches, evals, intrinsics=store.intrinsics, cube_mm=store.cube_mm,
                          make_loader=make_loader)
        runs[name] = (trainer.run(), trainer)
    (block, _), (front_run, trainer) = runs["block"], runs["front"]
    np.testing.assert_allclose([l for _, l in front_run.losses], [l for _, l in block.losses], rtol=1e-4)
    np.testing.assert_allclose([m for _, m in front_run.eval_mm], [m for _, m in block.eval_mm], rtol=1e-4)
    for a, b in zip(trainer.model.state_dict().values(), runs["block"][1].model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    assert trainer.model.front.capacity is not None and int(trainer.model.front.overflow) == 0
    logged = [json.loads(line) for line in (tmp_path / "front" / "metrics.jsonl").read_text().splitlines()]
    assert [r["front_capacity"] for r in logged if "loss" in r][-1] == trainer.model.front.capacity


def test_loader_counts_the_fixed_blocks_tiles_so_the_step_asks_the_device_nothing(tmp_path, tiny_store, monkeypatch):
    """StoreBatches(near_tiles=...) counts each grid's gather tiles in the worker (tiles_needed's
    numbers), and a fixed-capacity run from open_data sizes its block from them, never on the device."""
    from fastv2c.nn import gather
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.store.torch_dataset import StoreBatches, make_loader
    from fastv2c.train.distributed import DistInfo
    from fastv2c.train.trainer import open_data
    store = FrameStore.open(tiny_store)
    g = VoxelGrid(grid=32)
    batch = next(iter(StoreBatches(store, np.arange(8), 8, seed=4, grid=g, voxelize="cpu", near_tiles=2)))
    assert batch["near_tiles"].tolist() == [int(gather.tiles_needed(batch["voxels"][i:i + 1].float(), 2))
                                            for i in range(8)]
    assert "near_tiles" not in next(iter(StoreBatches(store, np.arange(8), 8, grid=g, voxelize="cpu")))
    with pytest.raises(ValueError, match="divisor of G / 2 = 16"):
        StoreBatches(store, np.arange(8), 8, grid=g, near_tiles=3)
    with pytest.raises(ValueError, match="voxelize='cpu'"):
        StoreBatches(store, np.arange(8), 8, grid=g, voxelize="none", near_tiles=2)
    cfg = TrainConfig(store=str(tiny_store), test_subject=0, out=str(tmp_path / "run"), grid=32, batch_size=4,
                      epochs=1, max_steps=3, gather_block=True, gather_tiles="fixed", eval_frames=0, progress=False)
    _, batches, _, _ = open_data(cfg, DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu")))

    def counted_on_the_device(*args, **kwargs):
        raise AssertionError("the step counted the tiles on the device")
    monkeypatch.setattr(gather, "tiles_needed", counted_on_the_device)
    trainer = Trainer(cfg, batches, None, intrinsics=store.intrinsics, cube_mm=store.cube_mm, make_loader=make_loader)
    assert batches.near_tiles == trainer.model.stem.tile
    result = trainer.run()
    assert result.steps == 3 and all(math.isfinite(l) for _, l in result.losses)
    assert trainer.model.stem.capacity is not None and int(trainer.model.stem.overflow) == 0
    logged = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["tile_capacity"] for r in logged if "loss" in r][-1] == trainer.model.stem.capacity


def test_compact_loader_gives_the_dense_loaders_grids_counts_and_losses(tmp_path, tiny_store):
    """voxelize='compact': the workers list the occupied voxels, the step sets them in a zeroed grid; the
    grids, the tile counts and a run's losses are the dense loader's."""
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.store.torch_dataset import StoreBatches, make_loader
    from fastv2c.train.distributed import DistInfo
    from fastv2c.train.trainer import open_data
    store = FrameStore.open(tiny_store)
    g = VoxelGrid(grid=32)
    dense = StoreBatches(store, np.arange(24), 8, seed=2, grid=g, voxelize="cpu", dtype=np.uint8, near_tiles=2)
    compact = StoreBatches(store, np.arange(24), 8, seed=2, grid=g, voxelize="compact", near_tiles=2)
    for a, b in zip(dense, compact):
        assert "voxels" not in b and b["occupied"].dtype == torch.int32
        grids = torch.zeros_like(a["voxels"])
        grids.view(-1)[b["occupied"].long()] = 1
        assert torch.equal(grids, a["voxels"]) and torch.equal(a["near_tiles"], b["near_tiles"])
    with pytest.raises(ValueError, match="int32"):
        StoreBatches(store, np.arange(24), 4000, grid=VoxelGrid(grid=88), voxelize="compact")
    losses = {}
    for mode in ("loader", "compact"):
        cfg = TrainConfig(store=str(tiny_store), test_subject=0, out=str(tmp_path / mode), grid=32, batch_size=4,
                          epochs=1, max_steps=3, gather_block=True, gather_tiles="fixed", voxelize=mode, eval_frames=8,
                          progress=False, log_every=1)
        _, batches, evals, _ = open_data(cfg, DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu")))
        assert batches.voxelize == {"loader": "cpu", "compact": "compact"}[mode] and batches.near_tiles == 2
        trainer = Trainer(cfg, batches, evals, intrinsics=store.intrinsics, cube_mm=store.cube_mm,
                          make_loader=make_loader)
        result = trainer.run()
        losses[mode] = ([l for _, l in result.losses], [m for _, m in result.eval_mm])
    assert losses["compact"] == losses["loader"]


def test_cli_errors_are_named(tmp_path, tiny_store, capsys):
    from fastv2c.cli import main
    assert main(["train", str(tmp_path / "nope"), "--test-subject", "0", "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["train", str(tiny_store), "--test-subject", "12", "--out", str(tmp_path / "o"), "--grid", "16"]) == 2
    assert "test_subject" in capsys.readouterr().err
    assert main(["train", str(tiny_store), "--test-subject", "0", "--grid", "20", "--out", str(tmp_path / "o")]) == 2
    assert "multiple of 8" in capsys.readouterr().err


cuda = pytest.mark.cuda


@pytest.mark.gpu
@cuda
def test_fast_profile_trains_on_cuda(tmp_path, tiny_store):
    """--fast on the GPU: Warp voxels in the step equal the C++ loader voxels; a few bf16 steps; resume works."""
    from fastv2c.store.torch_dataset import StoreBatches
    from fastv2c.store.frame_store import FrameStore
    from fastv2c.train.trainer import train
    store = FrameStore.open(tiny_store)
    g = VoxelGrid(grid=32)
    batch = next(iter(StoreBatches(store, np.arange(16), 16, seed=3, grid=g, voxelize="cpu")))
    vox = StepVoxelizer(g, store.intrinsics, torch.device("cuda"), torch.bfloat16)(batch)
    assert vox.is_cuda and torch.equal(vox.float().cpu(), batch["voxels"])
    kw = dict(store=str(tiny_store), test_subject=0, out=str(tmp_path), grid=32, epochs=1, progress=False,
              eval_frames=16, checkpoint_every=2, **fast_profile(1, 8, device="cuda"))  # grid 88's: gather, fixed tiles
    first = train(TrainConfig(**dict(kw, max_steps=2)))
    assert first.steps == 2 and all(math.isfinite(l) for _, l in first.losses)
    second = train(TrainConfig(**dict(kw, max_steps=4, resume=True)))
    assert second.steps == 4
    model, config = load_model(tmp_path / "model.safetensors", device="cuda")
    assert next(model.parameters()).is_cuda and config["train"]["amp"] == "bf16"


@pytest.mark.gpu
@cuda
def test_cuda_graphed_compile_gives_the_compiled_steps_losses(tmp_path, tiny_store):
    """compile_mode="reduce-overhead" (the forward and backward replayed from CUDA graphs): --fast's step
    with the fixed-capacity gather block gives the default mode's losses and weights, inductor recorded
    graphs and skipped none (a skip would leave the host launching every kernel, which the mode removes)."""
    from torch._dynamo.utils import counters
    from torch._inductor import cudagraph_trees
    from fastv2c.train.trainer import train
    settings = dict(fast_profile(1, 8, device="cuda"), voxelize="loader", num_workers=0, warmup_steps=0)
    kw = dict(store=str(tiny_store), test_subject=0, grid=32, epochs=1, progress=False, eval_frames=0, max_steps=6,
              **settings)
    plain = train(TrainConfig(out=str(tmp_path / "plain"), **kw))
    skips = counters["inductor"]["cudagraph_skips"]
    graphed = train(TrainConfig(out=str(tmp_path / "graphed"), compile_mode="reduce-overhead", **kw))
    assert counters["inductor"]["cudagraph_skips"] == skips
    manager = cudagraph_trees.get_manager(torch.cuda.current_device(), create_if_none_exists=False)
    assert manager is not None and sum(len(nodes) for nodes in manager.roots.values()) > 0, "no graph recorded"
    np.testing.assert_allclose([l for _, l in graphed.losses], [l for _, l in plain.losses], rtol=1e-4)
    torch.manual_seed(0)  # the runs' initial weights (the trainer seeds with cfg.seed = 0 before building)
    start = FastV2CNet(grid=32, dropout=settings["dropout"],
                       gather_block=settings["gather_block"]).state_dict()
    a, _ = load_model(tmp_path / "plain" / "model.safetensors")
    b, _ = load_model(tmp_path / "graphed" / "model.safetensors")
    moved = 0
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(x.float(), y.float(), rtol=1e-3, atol=1e-5, msg=name)
        moved += not torch.equal(x.float(), start[name].float())
    assert moved > len(start) // 2, "the runs barely trained: the comparison would prove nothing"


def test_sigkilled_cli_run_resumes_exactly(tmp_path, tiny_store):
    """Kill `fastv2c train` with SIGKILL once a checkpoint exists; --resume ends where a straight run ends."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from fastv2c.cli import main
    common = [str(tiny_store), "--test-subject", "4", "--grid", "16", "--epochs", "1", "--batch-size", "4",
              "--max-steps", "10", "--checkpoint-every", "2", "--eval-frames", "0", "--threads", "2", "--no-progress"]
    assert main(["train", *common, "--out", str(tmp_path / "straight")]) == 0
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "fastv2c", "train", *common, "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="2"))
    deadline = time.time() + 120
    while not (killed / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    step = load_checkpoint(killed / "checkpoint.pt")["position"]["step"]
    print(f"killed with the checkpoint at step {step}")
    assert 2 <= step <= 10
    assert main(["train", *common, "--out", str(killed), "--resume"]) == 0
    a, _ = load_model(tmp_path / "straight" / "model.safetensors")
    b, _ = load_model(killed / "model.safetensors")
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(x.float(), y.float(), rtol=1e-5, atol=1e-7), name


def test_compiled_network_trains_and_saves_the_plain_weights(tmp_path, hands):
    """--compile: the step runs through torch.compile, the checkpoint holds the uncompiled model's keys."""
    trainer = make_trainer(tmp_path, hands, grid=8, augment=None, epochs=1, lr=1e-3, compile=True, eval_frames=0,
                           dropout=0.0)
    before = _state(trainer)
    result = trainer.run()
    assert result.steps == 6 and all(math.isfinite(l) for _, l in result.losses)
    after = _state(trainer)
    assert set(after) == set(before) and not any(k.startswith("_orig_mod") for k in after)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    saved = load_checkpoint(tmp_path / "checkpoint.pt")
    assert set(saved["model"]) == set(before) and saved["config"]["train"]["compile"] is True


def test_graphed_compile_is_refused_under_ddp(tmp_path, hands):
    """compile_mode='reduce-overhead' is for one process: a distributed rank refuses it before wrapping."""
    from fastv2c.train.distributed import DistInfo
    g = VoxelGrid(grid=8)
    batches = TinyBatches(hands, np.arange(8), 4, grid=g, voxelize="cpu")
    cfg = TrainConfig(store="in-memory", test_subject=0, out=str(tmp_path), grid=8, compile=True,
                      compile_mode="reduce-overhead", progress=False)
    with pytest.raises(ValueError, match="one process only; leave it out under torchrun"):
        Trainer(cfg, batches, None, info=DistInfo(0, 2, 0, torch.device("cpu")))


def test_gather_block_training_matches_the_dense_run(tmp_path, hands):
    """--gather-block: the same steps give the same losses (float32 rounding) and state_dict keys."""
    kw = dict(grid=16, train=range(8), epochs=1, max_steps=4, lr=1e-3, eval_frames=0)
    dense = make_trainer(tmp_path / "dense", hands, **kw).run()
    gathered_trainer = make_trainer(tmp_path / "gather", hands, gather_block=True, **kw)
    assert gathered_trainer.model.gather_block
    gathered = gathered_trainer.run()
    np.testing.assert_allclose([l for _, l in gathered.losses], [l for _, l in dense.losses], rtol=1e-3)
    a = load_checkpoint(tmp_path / "dense" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "gather" / "checkpoint.pt")["model"]
    assert a.keys() == b.keys()
    # A fixed tile capacity, fitted to each batch before its forward: the same losses again.
    fixed_trainer = make_trainer(tmp_path / "fixed", hands, gather_block=True, gather_tiles="fixed", **kw)
    fixed = fixed_trainer.run()
    assert fixed_trainer.model.stem.capacity is not None and int(fixed_trainer.model.stem.overflow) == 0
    np.testing.assert_allclose([l for _, l in fixed.losses], [l for _, l in dense.losses], rtol=1e-3)
    # conv1 on the tiles as a matmul: the same losses again, and the trainer's block runs it so.
    matmul_trainer = make_trainer(tmp_path / "matmul", hands, gather_block=True, gather_first="matmul", **kw)
    assert matmul_trainer.model.stem.first == "matmul"
    matmul = matmul_trainer.run()
    np.testing.assert_allclose([l for _, l in matmul.losses], [l for _, l in dense.losses], rtol=1e-3)
    with pytest.raises(ValueError, match="gather_tiles"):
        make_trainer(tmp_path / "bad", hands, gather_block=True, gather_tiles="some", **kw)
    with pytest.raises(ValueError, match="gather_first"):
        make_trainer(tmp_path / "bad", hands, gather_block=True, gather_first="fft", **kw)
    with pytest.raises(ValueError, match="gather_first='matmul' is the gather block's"):
        make_trainer(tmp_path / "bad", hands, gather_first="matmul", **kw)
    with pytest.raises(ValueError, match="gather_block=True"):
        make_trainer(tmp_path / "bad", hands, gather_tiles="fixed", **kw)


def test_evaluation_leaves_the_fixed_tile_capacity_as_training_fitted_it(tmp_path, hands):
    """The held-out batches (another size, no augmentation) are evaluated with every tile listed: the
    capacity training fitted is not grown for them (a new capacity is a recompile and more work)."""
    trainer = make_trainer(tmp_path, hands, grid=16, train=range(8), epochs=1, max_steps=2, lr=1e-3,
                           gather_block=True, gather_tiles="fixed")
    trainer.run()
    stem = trainer.model.stem
    fitted = stem.capacity
    stem.capacity = 1  # far too small for any batch: a fitted evaluation would grow it
    assert trainer.evaluate() is not None
    assert stem.capacity == 1
    stem.capacity = fitted


def test_gather_block_cli_flag():
    import argparse
    from fastv2c.cli.train import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["s", "--test-subject", "0", "--gather-block"])).gather_block
    assert not config_from_args(parser.parse_args(["s", "--test-subject", "0"])).gather_block
    # --fast gathers at grids of 88 and above (faster there on a GPU and the CPU), unless told not to.
    def fast(*extra):
        return config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", *extra])).gather_block
    assert fast("--device", "cuda") and fast("--device", "cpu")
    assert not fast("--device", "cuda", "--no-gather-block") and not fast("--device", "cpu", "--grid", "24")
    assert fast("--device", "cpu", "--grid", "24", "--gather-block")
    assert not fast("--grid", "24") and fast("--grid", "24", "--gather-block") and fast("--grid", "128")
    tiles = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--gather-block", "--gather-tiles", "fixed"]))
    assert tiles.gather_tiles == "fixed"
    assert config_from_args(parser.parse_args(["s", "--test-subject", "0"])).gather_tiles == "listed"
    first = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--gather-block", "--gather-first", "matmul"]))
    assert first.gather_first == "matmul"
    assert config_from_args(parser.parse_args(["s", "--test-subject", "0"])).gather_first == "conv"
    conv = config_from_args(parser.parse_args(["s", "--test-subject", "0", "--fast", "--device", "cuda",
                                               "--gather-first", "conv"]))
    assert (conv.gather_block, conv.gather_first) == (True, "conv")
