"""The int8 CPU engine (``openvino-sparse-int8``: NNCF post-training quantization of the tail, calibrated
on generator frames) on a small grid: offered by name only, named as int8, within a stated distance
of float32. It runs in a child process, so OpenVINO's thread pool never shares this one with torch's."""

import importlib.util
import subprocess
import sys

import pytest

_CHECK = """
import sys, numpy as np, torch
sys.path.insert(0, sys.argv[1])
from test_inference import trained_like
from test_evaluate import tiny_config
from fastv2c.synth import generator as synth
from fastv2c.runtime import cpu_engines
from fastv2c.runtime.realtime import RealtimeEstimator

model = trained_like(head="integral")
cfg = dict(tiny_config(0), grid=24, head="integral")
q = RealtimeEstimator(model, cfg, device="cpu", network="openvino-sparse-int8", calibration_frames=16)
f = RealtimeEstimator(model, cfg, device="cpu", network="torch", dtype=torch.float32)
dist, spread = [], []
for subject, gesture in ((0, 0), (3, 7), (8, 16), (2, 3)):
    plan = synth.plan_sequence(5, subject, gesture, 10)
    img = synth.render_frame(plan, 5, subject, gesture, 4, full_frame=True).crop
    a, b = f.predict(img), q.predict(img)
    dist.append(np.linalg.norm(b - a, axis=1).mean())
    spread.append(np.linalg.norm(a - a.mean(0), axis=1).mean())
errors = []
for bad in (dict(calibration_frames=0),):
    try:
        RealtimeEstimator(model, cfg, device="cpu", network="openvino-sparse-int8", **bad)
    except ValueError as exc:
        errors.append(str(exc))
try:
    cpu_engines.make_engine("openvino-sparse-int8", model, 24)
except ValueError as exc:
    errors.append(str(exc))
print(q.network, "|", q.precision, "|", cpu_engines.resolve("auto"), "|", float(np.mean(dist)), "|",
      float(np.min(spread)), "|", " ; ".join(errors))
"""


def test_int8_engine_is_named_offered_by_name_only_and_close_to_float32():
    for package in ("openvino", "nncf"):
        if importlib.util.find_spec(package) is None:
            pytest.skip(f"{package} is not installed (pip install 'fastv2c[int8]')")
    tests = str(__import__("pathlib").Path(__file__).parent)
    done = subprocess.run([sys.executable, "-c", _CHECK, tests], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    name, precision, auto, dist, spread, errors = (p.strip() for p in done.stdout.strip().splitlines()[-1].split("|"))
    assert name == "openvino-sparse-int8" and precision.startswith("int8")
    assert auto != name  # never chosen silently
    assert float(spread) > 2.0, "the joints must differ, or the comparison says little"
    assert float(dist) < 1.0, dist  # mm, mean over joints and frames
    assert "calibration_frames must be a positive integer" in errors and "pass calibration grids" in errors
