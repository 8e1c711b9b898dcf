"""Library errors in library words: no module outside fastv2c/cli/ words a message in command-line flags
or warns by printing to stderr; a :class:`fastv2c.errors.Hint` names the argument, and the command line
puts its own flag in its place (fold mismatch, overwrite refusal, a tree of another layout, a damaged
store), and shows library warnings as one ``fastv2c CMD: warning:`` line."""

from __future__ import annotations

import ast
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from fastv2c import cli
from fastv2c.cli import command_options
from fastv2c.cli.flag_hints import as_flags as _as_flags, in_flags as _in_flags
from fastv2c.errors import Hint, hints_of, with_hints

SOURCE = Path(__file__).resolve().parents[1] / "fastv2c"
#: A command-line flag: two dashes, then a lower-case word (not "---", not inside a word).
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")

#: Library files whose messages still speak in flags (file under fastv2c/): none now; the set stays so
#: that a file excused again must be named here, and the check below keeps it from outliving its flags.
NOT_YET: set = set()


def _library_files():
    for path in sorted(SOURCE.rglob("*.py")):
        rel = path.relative_to(SOURCE).as_posix()
        if not rel.startswith("cli/"):
            yield rel, ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _docstrings(tree: ast.AST) -> set[int]:
    docs = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docs.add(id(first.value))
    return docs


def flag_words(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, flag)`` of every ``--flag`` in the string constants of ``tree`` outside docstrings:
    message text, f-string parts, and the pieces that helpers join into messages."""
    docs = _docstrings(tree)
    return [(node.lineno, flag) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
            for flag in FLAG.findall(node.value)]


def stderr_prints(tree: ast.AST) -> list[int]:
    """Lines of ``print(..., file=sys.stderr)`` calls: a library warns through warnings or logging."""
    return [node.lineno for node in ast.walk(tree)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print"
            and any(k.arg == "file" and ast.unparse(k.value) == "sys.stderr" for k in node.keywords)]


def test_no_library_message_names_a_flag():
    found = [f"fastv2c/{rel}:{line}: {flag}" for rel, tree in _library_files() if rel not in NOT_YET
             for line, flag in flag_words(tree)]
    assert not found, "library messages name arguments, not flags (fastv2c/cli/ adds those):\n" + "\n".join(found)


def test_no_library_module_prints_to_stderr():
    found = [f"fastv2c/{rel}:{line}" for rel, tree in _library_files() if rel not in NOT_YET
             for line in stderr_prints(tree)]
    assert not found, "use warnings.warn or logging, not print(file=sys.stderr):\n" + "\n".join(found)


def test_not_yet_lists_only_files_with_flags():
    """A file that no longer needs excusing (or was moved) leaves NOT_YET, so the set only shrinks."""
    trees = dict(_library_files())
    stale = sorted(rel for rel in NOT_YET if rel not in trees or not (flag_words(trees[rel]) or stderr_prints(trees[rel])))
    assert not stale, f"remove from NOT_YET: {stale}"


def test_the_scan_sees_messages_and_skips_docstrings():
    tree = ast.parse('def f(x):\n    """Use ``--flag`` here."""\n    hint = " (use --dataset nyu)"\n'
                     '    raise ValueError(f"{x}: pass --allow-fold-mismatch" + hint)\n'
                     '    print("warning", file=sys.stderr)\n')
    assert sorted(flag_words(tree)) == [(3, "--dataset"), (4, "--allow-fold-mismatch")]
    assert stderr_prints(tree) == [5]
    assert flag_words(ast.parse('x = "a---b, 2--3, well-known --"')) == []


# ---- the hints: Python words in the library, flags on the command line ----------------------------

def as_flags(hint, command):
    return _as_flags(hint, command, command_options)


def in_flags(exc, command):
    return _in_flags(exc, command, command_options)


def test_hint_spellings():
    assert str(Hint(overwrite=True)) == "overwrite=True"
    assert str(Hint(dataset="nyu")) == "dataset='nyu'"
    assert str(Hint("results_out")) == "results_out"
    assert str(Hint(job="preprocess", overwrite=True)) == "preprocess(..., overwrite=True)"
    assert str(Hint("centers", job="preprocess")) == "preprocess(..., centers=...)"
    assert as_flags(Hint(overwrite=True), "export-centers") == "--overwrite"
    assert as_flags(Hint(dataset="nyu"), "preprocess") == "--dataset nyu"
    assert as_flags(Hint(test_subject=2), "evaluate") == "--test-subject 2"
    assert as_flags(Hint("results_out"), "evaluate") == "--results-out"
    assert as_flags(Hint(job="preprocess", overwrite=True), "train") == "`fastv2c preprocess --overwrite`"
    assert as_flags(Hint("centers", job="preprocess"), "export-centers") == "`fastv2c preprocess --centers`"


def test_a_hint_the_command_cannot_spell_keeps_its_python_words():
    assert as_flags(Hint(allow_gaps=True), "train") is None  # train has no --allow-gaps
    assert as_flags(Hint(job="nonsense", overwrite=True), "train") is None
    assert as_flags(Hint(skip_bad=False), "preprocess") is None  # no flag turns it off
    exc = with_hints(ValueError("x; pass allow_gaps=True to write them"), Hint(allow_gaps=True))
    assert in_flags(exc, "train") == "x; pass allow_gaps=True to write them"
    assert in_flags(exc, "export-centers") == "x; pass --allow-gaps to write them"
    assert in_flags(ValueError("plain"), "train") == "plain" and hints_of(ValueError("plain")) == ()


# ---- representative cases, library and command line ------------------------------------------------

@pytest.fixture()
def quiet_debug(monkeypatch):
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny network trained with subject 2 held out."""
    from fastv2c.nn.weights import save_safetensors
    from test_evaluate import tiny_config, tiny_model
    path = tmp_path_factory.mktemp("words") / "model.safetensors"
    save_safetensors(path, tiny_model().state_dict(), tiny_config(2))
    return path


def test_fold_mismatch(tiny_store, checkpoint, tmp_path, capsys, quiet_debug):
    from fastv2c.eval.evaluate import evaluate_fold
    with pytest.raises(ValueError, match=r"evaluate it with test_subject=2 \(or pass allow_fold_mismatch=True "
                                         r"to do it anyway\)") as exc:
        evaluate_fold(checkpoint, tiny_store, 3, out_dir=tmp_path, progress=False)
    assert not FLAG.findall(str(exc.value))
    assert cli.main(["evaluate", str(checkpoint), str(tiny_store), "--test-subject", "3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fastv2c evaluate: error: ") and err.count("\n") == 1
    assert "evaluate it with --test-subject 2 (or pass --allow-fold-mismatch to do it anyway)" in err


def test_overwrite_refusal(tiny_store, tmp_path, capsys, quiet_debug):
    from fastv2c.store import write_center_dir
    out = tmp_path / "centers"
    write_center_dir(tiny_store, "com", out)
    with pytest.raises(FileExistsError, match="pass overwrite=True to replace them") as exc:
        write_center_dir(tiny_store, "com", out)
    assert not FLAG.findall(str(exc.value))
    assert cli.main(["export-centers", str(tiny_store), str(out), "--refs", "com"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fastv2c export-centers: error: ") and "; pass --overwrite to replace them" in err


def test_a_tree_of_another_layout(tiny_store, tmp_path, capsys, quiet_debug):
    from fastv2c.datasets import parts
    msra_tree = Path(tiny_store).parent / "msra"
    with pytest.raises(FileNotFoundError, match=r"it looks like an MSRA tree: use dataset='msra'\)"):
        parts("nyu", msra_tree)
    assert cli.main(["preprocess", str(msra_tree), str(tmp_path / "store"), "--dataset", "nyu"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fastv2c preprocess: error: ") and "(it looks like an MSRA tree: use --dataset msra)" in err
    assert not (tmp_path / "store").exists()


def test_a_damaged_store_names_the_job_that_rebuilds_it(tiny_store, checkpoint, tmp_path, capsys, quiet_debug):
    from fastv2c.store import FrameStore, StoreDamaged
    store = shutil.copytree(tiny_store, tmp_path / "store")
    subject = np.load(store / "subject.npy")
    np.save(store / "subject.npy", subject[::-1].copy())  # same shape and dtype, other contents
    with pytest.raises(StoreDamaged, match=r"rebuild the store with preprocess\(\.\.\., overwrite=True\)"):
        FrameStore.open(store, verify=True)
    assert cli.main(["evaluate", str(checkpoint), str(store), "--test-subject", "2", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "subject.npy differs from its checksum" in err and "rebuild the store with `fastv2c preprocess --overwrite`" in err


def test_evaluate_warns_once_about_frames_without_a_reference_point(tiny_store, checkpoint, tmp_path, capsys):
    """Before: print("warning: ...", file=sys.stderr), which a caller could neither catch nor silence."""
    from fastv2c.store import FrameStore
    from fastv2c.eval.evaluate import evaluate_fold
    store = shutil.copytree(tiny_store, tmp_path / "store")
    with FrameStore.open(store) as opened:
        holes = np.array(opened.refs)
        holes[np.flatnonzero(np.asarray(opened.subject) == 2)[:1]] = np.nan
        opened.save_refs("holes", holes)
    with pytest.warns(UserWarning, match=r"1 of \d+ frames of subject 2 have no reference point in source 'holes'"):
        r = evaluate_fold(checkpoint, store, 2, refs="holes", out_dir=tmp_path / "lib", progress=False, skeletons=0)
    assert r["frames_invalid_refs"] == 1
    assert "warning" not in capsys.readouterr().err  # through warnings only
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        assert cli.main(["evaluate", str(checkpoint), str(store), "--test-subject", "2", "--refs", "holes", "--out",
                         str(tmp_path / "cli"), "--skeletons", "0", "--no-progress"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "no reference point" in line]
    assert lines == [f"fastv2c evaluate: warning: 1 of {r['frames_in_fold']} frames of subject 2 have no reference "
                     "point in source 'holes' and cannot be evaluated"], err
    assert "UserWarning" not in err


def test_a_refused_resume(tiny_store, tmp_path, capsys, quiet_debug, monkeypatch):
    """Before: the library's ResumeMismatch said "--resume: ... Pass --batch-size 4 ... or --allow-change
    batch_size"; now it names the arguments and `fastv2c train` spells the same refusal in its flags."""
    import fastv2c.train.config as train_config
    from fastv2c.train.config import ResumeMismatch, TrainConfig
    from fastv2c.train.trainer import train
    common = [str(tiny_store), "--test-subject", "2", "--out", str(tmp_path), "--grid", "16", "--epochs", "1",
              "--batch-size", "4", "--checkpoint-every", "2", "--eval-frames", "0", "--threads", "2", "--no-progress"]
    monkeypatch.setattr(train_config, "_AMP_NOTED", set())  # the amp note is once a process
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert cli.main(["train", *common, "--max-steps", "2", "--amp", "fp16"]) == 0
    err = capsys.readouterr().err
    assert "fastv2c train: warning: amp='fp16' on cpu: float32 instead (fp16 autocast is for CUDA)\n" in err, err
    settings = dict(store=str(tiny_store), test_subject=2, out=str(tmp_path), grid=16, epochs=1, checkpoint_every=2,
                    eval_frames=0, threads=2, progress=False, amp="fp16", resume=True, max_steps=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ResumeMismatch) as exc:
            train(TrainConfig(**settings, batch_size=8))
    text = str(exc.value).replace(str(tmp_path), "OUT")
    assert text == ("resume: checkpoint OUT/checkpoint.pt was trained with batch_size=4; this run asks for "
                    "batch_size=8. Pass the checkpoint's values to continue it exactly, or allow_change='batch_size' "
                    "to accept the change (recorded in the checkpoint's config and metrics.jsonl)."), text
    assert not FLAG.findall(text)
    assert cli.main(["train", *common, "--max-steps", "4", "--amp", "fp16", "--resume", "--batch-size", "8"]) == 2
    err = capsys.readouterr().err.replace(str(tmp_path), "OUT")
    assert err.startswith("fastv2c train: error: --resume: checkpoint OUT/checkpoint.pt was trained with batch_size=4;")
    assert "Pass --batch-size 4 to continue it exactly, or --allow-change batch_size to accept the change" in err, err
    with pytest.raises(ResumeMismatch, match="or train a new run in another out folder") as exc:
        train(TrainConfig(**settings, batch_size=4, seed=1))
    assert not FLAG.findall(str(exc.value).replace(str(tmp_path), ""))
    assert cli.main(["train", *common, "--max-steps", "4", "--amp", "fp16", "--resume", "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "seed makes the run what it is: pass --seed 0 to continue it, or train a new run in another --out." in err
