"""bench/report.py renders every committed result file, so docs/benchmarks.md can always be regenerated."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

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
