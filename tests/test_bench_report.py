"""bench/report.py renders every committed result file, so docs/benchmarks.md can always be regenerated."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_report_renders_the_committed_results(tmp_path):
    shutil.copytree(ROOT / "docs", tmp_path / "docs")  # report.py names files relative to the repo root
    results = tmp_path / "docs" / "results"
    doc = tmp_path / "docs" / "benchmarks.md"
    hand_written = doc.read_text().split("<!-- results:begin -->")[0]
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "report.py")], capture_output=True, text=True,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    text = doc.read_text()
    assert text.startswith(hand_written), "the hand-written part above the markers must stay as it is"
    # Every JSON got a section, and the headline numbers appear as the benchmarks wrote them.
    for f in results.glob("*/*.json"):
        assert f"#### {f.stem} (" in text, f"no section for {f}"
    e2e = json.loads((results / "h100" / "bench_e2e.json").read_text())
    assert f"{e2e['realtime']['median_ms']:.3g}" in text
    assert (doc.parent / "benchmarks.png").is_file()
    # The committed doc is the generated one: regenerating changes nothing.
    assert text == (ROOT / "docs" / "benchmarks.md").read_text(), "docs/benchmarks.md is stale: run bench/report.py"


def _collect(*argv):
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import collect
    finally:
        sys.path.pop(0)
    return collect.main([str(a) for a in argv])


def test_collect_names_phase_results_and_never_overwrites_silently(tmp_path, capsys):
    import tarfile
    phase = tmp_path / "phases" / "train-e2e"
    (phase / "eval-fast-gather-block").mkdir(parents=True)
    (phase / "bench_e2e.json").write_text('{"a": 1}')
    (phase / "eval-fast-gather-block" / "fold3.json").write_text('{"mean_error_mm": 5.6}')
    (phase / "train-fast-gather-block-metrics.jsonl").write_text('{"event": "start"}\n')
    (phase / "train_fast.log").write_text("not a result")
    tgz = tmp_path / "train-e2e.tgz"
    with tarfile.open(tgz, "w:gz") as tar:
        tar.add(phase, arcname="train-e2e")
    results = tmp_path / "results"
    assert _collect(tgz, "--machine", "h100", "--results", results) == 0
    got = sorted(p.name for p in (results / "h100").iterdir())
    assert got == ["bench_e2e.json", "eval_fold3_fast_gather_block.json", "train_fold3_fast_gather_block_metrics.jsonl"]
    (phase / "bench_e2e.json").write_text('{"a": 2}')
    assert _collect(phase, "--machine", "h100", "--results", results) == 0
    assert json.loads((results / "h100" / "bench_e2e.json").read_text()) == {"a": 1}, "replaced without --force"
    assert _collect(phase, "--machine", "h100", "--results", results, "--force") == 0
    assert json.loads((results / "h100" / "bench_e2e.json").read_text()) == {"a": 2}
    # The same benchmark from two phases is refused, as is a path that is no phase.
    other = tmp_path / "phases" / "bench"
    other.mkdir()
    (other / "bench_e2e.json").write_text("{}")
    assert _collect(phase, other, "--machine", "h100", "--results", results) == 2
    assert "more than one phase" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="not a phase folder"):
        _collect(tmp_path / "nope", "--machine", "h100", "--results", results)
