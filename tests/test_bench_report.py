"""bench/report.py renders every committed result file into docs/benchmarks.md: the headline table first,
every figure with its machine, date and command, the 9-fold table from one file per fold."""

import importlib.util
import json
import re
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATE = re.compile(r"20\d\d-\d\d-\d\d")
#: Words about how the project was built, which the doc must not use.
HISTORY = re.compile(r"\bsessions?\b|\brounds?\b|\bissues? ?#?\d+|\bengineers?\b|device (?:tool|budget|call)|\.device/",
                     re.IGNORECASE)
NOTES = re.compile(r"NOTES\s*§")


def _report_module():
    spec = importlib.util.spec_from_file_location("bench_report", ROOT / "bench" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


report = _report_module()


@pytest.fixture()
def docs(tmp_path):
    """A copy of docs/ (the results and the doc), so a test may add files and regenerate."""
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    return tmp_path / "docs"


def run_report(docs: Path) -> int:
    return report.main(["--results", str(docs / "results"), "--doc", str(docs / "benchmarks.md")])


def block(text: str, name: str) -> str:
    return text[text.index(report.begin(name)):text.index(report.end(name))]


def table_rows(text: str) -> list[list[str]]:
    """The body rows of the first Markdown table in ``text``, as stripped cells."""
    lines = [line for line in text.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split(" | ")] for line in lines[2:]]


def outside_blocks(text: str) -> str:
    for name in report.BLOCKS:
        text = text[:text.index(report.begin(name))] + text[text.index(report.end(name)):]
    return text


def test_the_committed_doc_is_the_generated_one(docs):
    hand_written = outside_blocks((docs / "benchmarks.md").read_text())
    subprocess.run([sys.executable, str(ROOT / "bench" / "report.py"), "--results", str(docs / "results"),
                    "--doc", str(docs / "benchmarks.md")], check=True, capture_output=True, text=True, timeout=600)
    text = (docs / "benchmarks.md").read_text()
    assert outside_blocks(text) == hand_written, "the hand-written text around the blocks must stay as it is"
    assert text == (ROOT / "docs" / "benchmarks.md").read_text(), "docs/benchmarks.md is stale: run bench/report.py"
    assert (docs / "benchmarks.png").is_file()


def test_every_result_file_is_shown_or_said_to_be_kept(docs):
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    for f in sorted((docs / "results").rglob("*.json*")):
        if f.name == "sources.json":
            continue
        rel = f.relative_to(docs / "results").as_posix()
        assert f"`{rel}`" in text, f"{rel} appears nowhere in the doc"


def test_the_headline_table_comes_first_and_every_row_says_machine_date_and_command():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    first_section = re.search(r"^## (.+)$", text, re.MULTILINE).group(1)
    assert first_section == "Headline figures"
    assert text.index(report.begin("headline")) < text.index("\n|"), "the headline table is the doc's first table"
    rows = table_rows(block(text, "headline"))
    assert len(rows) >= 15
    for what, figure, machine, date, command in rows:
        assert what and figure and machine, (what, figure, machine)
        assert DATE.fullmatch(date.split(", ")[0]) and all(DATE.fullmatch(d) for d in date.split(", ")), date
        assert command.startswith("`") or "9-fold" in command, command
        # A GPU figure names the card, a CPU figure the CPU model and whether it has bf16 instructions.
        assert re.search(r"H100|H200|bf16|CPU model not recorded", machine), machine
    whats = " ".join(r[0] for r in rows)
    for needed in ("Warp voxelizer", "C++ voxelizer", "FastPredictor.fastest", "One frame", "3 training epochs",
                   "Preprocessing", "Live loop", "CPU inference", "integral head", "dense head", "9-fold"):
        assert needed in whats, f"no headline row for {needed}"
    e2e = json.loads((ROOT / "docs/results/h100/bench_e2e.json").read_text())
    assert f"median {e2e['realtime']['median_ms']:.2f} ms" in block(text, "headline")


def test_every_section_of_a_result_file_carries_its_date_machine_and_command():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    sections = re.findall(r"^#### `([^`]+)`\n\n(.+)$", text, re.MULTILINE)
    assert len(sections) >= 30
    for rel, stamp in sections:
        date, machine, *rest = stamp.split(" · ")
        assert DATE.match(date), (rel, stamp)
        assert machine and rest and rest[-1].startswith("`") and rest[-1].endswith("`"), (rel, stamp)


def test_the_doc_has_no_words_about_how_the_project_was_built():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    found = sorted({m.group(0) for m in (*HISTORY.finditer(text), *NOTES.finditer(text))})
    assert not found, f"docs/benchmarks.md speaks of its own history: {found}"


def test_the_fold_table_matches_the_fold_files():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    folds = sorted((ROOT / "docs" / "results").glob("*/folds-v2/fold*.json"))
    means = {int(f.stem[4:]): json.loads(f.read_text())["mean_error_mm"] for f in folds}
    rows = table_rows(block(text, "folds"))
    assert [int(r[0]) for r in rows] == sorted(means)
    assert [float(r[2]) for r in rows] == [round(means[k], 2) for k in sorted(means)]
    assert f"mean of the fold means **{statistics.mean(means.values()):.2f} mm**" in text
    assert f"standard deviation {statistics.stdev(means.values()):.2f} mm" in text
    # The section the lead-in promises is there, and the fold rows sit in it.
    assert text.index("### The 9-fold protocol on generator version 2") < text.index(report.begin("folds"))


def _add_fold(docs: Path, k: int, subject: int, mean: float, machine: str = "h100") -> Path:
    d = json.loads((docs / "results/h100/folds-v2/fold4.json").read_text())
    d.update(test_subject=subject, trained_test_subject=subject, mean_error_mm=mean)
    path = docs / "results" / machine / "folds-v2" / f"fold{k}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(d))
    return path


def test_adding_a_fold_file_adds_its_row_to_the_table_the_mean_and_the_headline(docs):
    folds = lambda: sorted(int(f.stem[4:]) for f in (docs / "results").glob("*/folds-v2/fold?.json"))
    if len(folds()) == 9:  # all nine run: take one H100 fold's files away, to add it back as a new file
        for f in (docs / "results/h100/folds-v2").glob("fold6*"):
            f.unlink()
    before = folds()
    new = min(set(range(9)) - set(before))
    _add_fold(docs, new, new, 6.0)
    assert run_report(docs) == 0
    text = (docs / "benchmarks.md").read_text()
    rows = table_rows(block(text, "folds"))
    assert [r[0] for r in rows] == [str(k) for k in sorted(before + [new])]
    row = next(r for r in rows if r[0] == str(new))
    assert row[2] == "6.00" and row[8] == "H100"
    # No localize log beside it: its localize seconds are unknown; the evaluation's are its own.
    d = json.loads((docs / f"results/h100/folds-v2/fold{new}.json").read_text())
    assert row[5] == "-" and row[7] == f"{d['seconds']:.0f}"
    means = [json.loads(f.read_text())["mean_error_mm"] for f in (docs / "results").glob("*/folds-v2/fold*.json")]
    assert len(means) == len(before) + 1
    n = len(means)
    assert f"{n} of 9 folds, integral head: mean of the fold means **{statistics.mean(means):.2f} mm**" in text
    missing = sorted(set(range(9)) - set(folds()))
    if len(missing) > 1:
        assert f"Not run yet: folds {', '.join(map(str, missing))}." in text
    elif missing:
        assert f"Not run yet: fold {missing[0]}." in text
    else:
        assert "Not run yet" not in block(text, "folds")
    assert f"{n} of 9 folds: mean {statistics.mean(means):.2f} mm" in block(text, "headline")
    # Its command is the folder's, with its fold number; its date the file's own (it has no training log).
    assert f"`FASTV2C_VOXELIZE=loader bash bench/gpu_train.sh OUT {new} integral integral`" in row[10]


def test_a_fold_file_that_holds_another_subject_out_is_refused_by_name(docs, capsys):
    before = (docs / "benchmarks.md").read_text()
    _add_fold(docs, 5, 4, 6.0)
    assert run_report(docs) == 2
    assert "fold5.json: named fold 5 but holds subject 4 out" in capsys.readouterr().err
    assert (docs / "benchmarks.md").read_text() == before


def test_a_fold_found_twice_is_refused(docs, capsys):
    _add_fold(docs, 4, 4, 6.0, machine="h200")
    assert run_report(docs) == 2
    assert "fold 4 is in both" in capsys.readouterr().err


def test_a_sources_entry_is_not_applied_to_another_version_of_its_file(docs, caplog):
    path = docs / "results/cpu-2core/bench_voxelize_cpu.json"
    d = json.loads(path.read_text())
    d["machine"]["loadavg"] = [0.0, 0.0, 0.0]  # a rerun of the benchmark: the same name, other contents
    path.write_text(json.dumps(d))
    assert run_report(docs) == 0
    assert "describes another version of the file" in caplog.text
    text = (docs / "benchmarks.md").read_text()
    stamp = re.search(r"^#### `cpu-2core/bench_voxelize_cpu.json`\n\n(.+)$", text, re.MULTILINE).group(1)
    assert "(file date)" in stamp and "bench/bench_voxelize_cpu.py (options not recorded)" in stamp


def test_a_new_machine_folder_and_a_new_doc_get_every_block(tmp_path):
    results = tmp_path / "results" / "mybox"
    results.mkdir(parents=True)
    shutil.copy(ROOT / "docs/results/h200/inference.json", results / "inference.json")
    doc = tmp_path / "benchmarks.md"
    assert report.main(["--results", str(tmp_path / "results"), "--doc", str(doc)]) == 0
    text = doc.read_text()
    for name in report.BLOCKS:
        assert report.begin(name) in text and report.end(name) in text
    stamp = re.search(r"^#### `mybox/inference.json`\n\n(.+)$", text, re.MULTILINE).group(1)
    assert stamp.startswith(tuple("0123456789")) and "(file date) · mybox · `bench/bench_inference.py" in stamp
    assert "(no `docs/results/<machine>/folds-v2/foldK.json` yet)" in block(text, "folds")


def test_a_doc_without_a_block_is_refused_by_marker(docs, capsys):
    path = docs / "benchmarks.md"
    path.write_text(path.read_text().replace(report.begin("live"), ""))
    assert run_report(docs) == 2
    assert "<!-- generated:live:begin -->" in capsys.readouterr().err


def test_a_bad_sources_json_is_refused_by_file(docs, capsys):
    (docs / "results/h100/sources.json").write_text("{not json")
    assert run_report(docs) == 2
    assert "h100/sources.json: not valid JSON" in capsys.readouterr().err


def test_a_result_in_another_layout_is_shown_as_key_value_lines_and_a_broken_one_named(docs, caplog, capsys):
    odd = docs / "results/h100/bench_e2e.json"
    odd.write_text(json.dumps({"bench": "e2e", "frames": 10}))  # what an older bench_e2e.py might write
    assert run_report(docs) == 0
    assert "bench_e2e.json: not in the layout its renderer expects" in caplog.text
    text = (docs / "benchmarks.md").read_text()
    assert "- frames: 10" in text
    assert "headline 'One frame" in caplog.text and "(`bench_e2e`) | median 1.38" not in text
    odd.write_text("{truncated")
    assert run_report(docs) == 2
    assert "bench_e2e.json: not valid JSON" in capsys.readouterr().err


def test_training_run_reads_span_steady_rate_and_epochs():
    records = [{"event": "start", "time": 100.0, "config": {"train": {"head": "integral", "test_subject": 2,
                                                                       "batch_size": 8, "dropout": 0.0}}},
               {"step": 20, "epoch": 0, "frames_per_s": 10.0, "time": 110.0},
               {"step": 40, "epoch": 1, "frames_per_s": 300.0, "time": 120.0},
               {"step": 60, "epoch": 1, "frames_per_s": 100.0, "time": 130.0},
               {"step": 80, "epoch": 2, "frames_per_s": 200.0, "time": 140.0},
               {"event": "epoch_end", "epoch": 1, "eval_mm": 9.5}, {"event": "epoch_end", "epoch": 2, "eval_mm": 7.25},
               {"event": "final", "step": 80, "time": 151.5}]
    run = report.training_run(records)
    assert (run.fold, run.head, run.steps, run.batch) == (2, "integral", 80, 8)
    assert run.span_s == 51.5
    assert run.steady_frames_per_s == 200.0  # the first epoch's warm-up rate left out
    assert run.held_out_mm == [9.5, 7.25]
    assert report.training_run(records[:-1]) is None  # a run that never finished has no span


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
    # Two folds of one tag in one phase: bench/gpu_train.sh's foldK- names keep their logs apart.
    (phase / "eval-fast").mkdir()
    for k in (5, 6):
        (phase / "eval-fast" / f"fold{k}.json").write_text(f'{{"test_subject": {k}}}')
        (phase / f"fold{k}-train-fast-metrics.jsonl").write_text(f'{{"event": "start", "fold": {k}}}\n')
        (phase / f"fold{k}-localize.log").write_text(f"localize_s {20 + k}\n")
    tgz = tmp_path / "train-e2e.tgz"
    with tarfile.open(tgz, "w:gz") as tar:
        tar.add(phase, arcname="train-e2e")
    results = tmp_path / "results"
    assert _collect(tgz, "--machine", "h100", "--results", results) == 0
    got = sorted(p.name for p in (results / "h100").iterdir())
    assert got == ["bench_e2e.json", "eval_fold3_fast_gather_block.json", "eval_fold5_fast.json",
                   "eval_fold5_fast_localize.log", "eval_fold6_fast.json", "eval_fold6_fast_localize.log",
                   "train_fold3_fast_gather_block_metrics.jsonl", "train_fold5_fast_metrics.jsonl",
                   "train_fold6_fast_metrics.jsonl"]
    for k in (5, 6):
        assert json.loads((results / "h100" / f"train_fold{k}_fast_metrics.jsonl").read_text())["fold"] == k
        assert (results / "h100" / f"eval_fold{k}_fast_localize.log").read_text() == f"localize_s {20 + k}\n"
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
