"""One core count for the package: :func:`fastv2c.checks.usable_cores`, which every default uses."""

from __future__ import annotations

import os
from pathlib import Path

from fastv2c import checks

ROOT = Path(__file__).resolve().parents[1]


def test_usable_cores_follows_the_affinity(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3, 5}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert checks.usable_cores() == 2
    assert checks.check_threads(None) == 2


def test_usable_cores_without_affinity_is_the_cpu_count_or_one(monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    assert checks.usable_cores() == 6
    monkeypatch.setattr(os, "cpu_count", lambda: None)  # the OS cannot tell
    assert checks.usable_cores() == 1


def test_preprocess_default_workers_are_two_per_usable_core(monkeypatch):
    from fastv2c import jobs
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert jobs.worker_count(None, per_core=2) == 6 and jobs.worker_count(None) == 3


def test_nothing_else_counts_cores():
    """The package and the benchmarks ask checks.usable_cores(); no second copy of the rule."""
    copies = [f"{path.relative_to(ROOT)}:{n}" for folder in ("fastv2c", "bench") for path in (ROOT / folder).rglob("*.py")
              if path != ROOT / "fastv2c" / "checks.py"
              for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
              if "sched_getaffinity" in line or "cpu_count()" in line]
    # bench_e2e, bench_heads and bench_voxelize_gpu record os.cpu_count() as a fact of the machine in their
    # results (the CPUs it has, not the cores this run may use): that is not a core count for work.
    recorded = {"bench/bench_e2e.py", "bench/bench_heads.py", "bench/bench_voxelize_gpu.py"}
    assert [c for c in copies if c.split(":")[0] not in recorded] == []
