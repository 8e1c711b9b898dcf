"""AUC (area under the success curve over 0..max_mm, divided by max_mm) in metrics, score and evaluate,
checked against computations written here: the closed form and a numerical integral of the curve."""

import json
import math

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.eval import folds as F
from fastv2c.eval import metrics
from fastv2c.eval import results as R
from fastv2c.datasets import MSRA

_trapezoid = getattr(np, "trapezoid", None) or np.trapz  # numpy 2 renamed trapz


def _case(seed=0, frames=200, scale=30.0):
    """Frames whose joints are off by random amounts, a few far beyond 80 mm, one exact."""
    rng = np.random.default_rng(seed)
    gt = rng.uniform(-80, 80, (frames, 21, 3)) + np.array([0.0, 0.0, 400.0])
    pred = gt + rng.normal(0.0, 1.0, gt.shape) * rng.gamma(2.0, scale / 2.0, (frames, 1, 1))
    pred[0] = gt[0]
    pred[1] += 120.0
    return pred, gt


def _max_errors(pred, gt):
    return np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=2).max(axis=1)


def _closed_form(pred, gt, max_mm):
    e = _max_errors(pred, gt)
    return float(np.mean(np.minimum(np.maximum(1.0 - e / max_mm, 0.0), 1.0)))


def _integrated(pred, gt, max_mm, step=0.001):
    """Area under the success curve (fraction of frames with max error <= D) on a fine grid, / max_mm."""
    e = _max_errors(pred, gt)
    d = np.linspace(0.0, max_mm, int(round(max_mm / step)) + 1)
    fraction = (e[None, :] <= d[:, None]).mean(axis=1)
    return float(_trapezoid(fraction, d) / max_mm)


@pytest.mark.parametrize("max_mm", [80.0, 40.0, 12.5])
def test_auc_is_the_area_under_the_success_curve(max_mm):
    pred, gt = _case(scale=max_mm / 3.0)
    got = metrics.auc(pred, gt, max_mm)
    assert got == pytest.approx(_closed_form(pred, gt, max_mm), abs=1e-12)
    assert got == pytest.approx(_integrated(pred, gt, max_mm), abs=1e-4)
    assert 0.05 < got < 0.95  # a case that is neither trivial end


def test_auc_edge_cases():
    gt = np.zeros((5, 21, 3))
    assert metrics.auc(gt, gt) == 1.0
    far = gt.copy()
    far[:, 3, 0] = 80.0  # exactly at the range's end: 0
    assert metrics.auc(far, gt) == 0.0
    far[:, 3, 0] = 500.0
    assert metrics.auc(far, gt) == 0.0
    half = gt.copy()
    half[:, 0, 2] = 40.0
    assert metrics.auc(half, gt) == 0.5
    assert metrics.auc(half, gt, max_mm=160) == 0.75
    assert metrics.auc_of_max_errors([0.0, 80.0, 40.0, 1000.0]) == pytest.approx(0.375)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "many", None, True])
def test_a_bad_range_is_a_clear_error(bad):
    gt = np.zeros((2, 21, 3))
    with pytest.raises(ValueError, match="max_mm must be a positive finite number"):
        metrics.auc(gt, gt, bad)
    with pytest.raises(ValueError, match="max_mm"):
        metrics.summary(gt, gt, auc_max_mm=bad)


def test_summary_states_the_auc_and_its_definition():
    pred, gt = _case(seed=1)
    s = metrics.summary(pred, gt, auc_max_mm=50)
    assert s["auc"] == pytest.approx(_closed_form(pred, gt, 50.0), abs=1e-12)
    assert s["auc_max_mm"] == 50.0
    assert "0 to 50 mm" in s["auc_definition"] and "clip(1 - e / 50, 0, 1)" in s["auc_definition"]
    assert metrics.summary(pred, gt)["auc_max_mm"] == 80.0
    json.dumps(s)  # JSON-ready


def test_the_cli_default_is_the_library_default():
    from fastv2c.cli.auc import DEFAULT_MAX_MM
    assert DEFAULT_MAX_MM == metrics.AUC_MAX_MM == 80.0


# --- score and evaluate on the same predictions ------------------------------------------------

def _read_uvd_mm(path, camera):
    """The results file as mm, parsed and converted here (x = (u - cx) d / fx, y = (cy - v) d / |fy|)."""
    fx, fy, cx, cy = camera
    uvd = np.loadtxt(path, ndmin=2).reshape(-1, 21, 3)
    u, v, d = uvd[..., 0], uvd[..., 1], uvd[..., 2]
    return np.stack([(u - cx) * d / fx, (cy - v) * d / abs(fy), d], axis=-1)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """``fastv2c evaluate --results-out`` of a tiny network on a tiny store (subject 2), at 80 and 500 mm
    (the untrained network's worst joints are 150 to 500 mm off: at 80 mm the AUC is 0)."""
    from fastv2c.store.build import preprocess
    from fastv2c.nn.weights import save_safetensors
    from test_evaluate import tiny_config, tiny_model
    from test_msra_reader import write_tree

    base = tmp_path_factory.mktemp("auc")
    store = preprocess(write_tree(base / "MSRA", frames=2, seed=3), base / "store", workers=1, progress=False)
    ckpt = base / "fold2" / "model.safetensors"
    save_safetensors(ckpt, tiny_model().state_dict(), tiny_config(2))
    runs = {}
    for max_mm in ("80", "500"):
        out = base / f"eval{max_mm}"
        argv = ["evaluate", str(ckpt), str(store), "--test-subject", "2", "--out", str(out), "--backend", "numpy",
                "--results-out", str(out / "results.txt"), "--skeletons", "0", "--no-progress"]
        assert main(argv + ([] if max_mm == "80" else ["--max-mm", max_mm])) == 0
        runs[max_mm] = out
    return store, runs


@pytest.mark.parametrize("max_mm", ["80", "500"])
def test_score_and_evaluate_give_the_auc_computed_here(evaluated, tmp_path, capsys, max_mm):
    from fastv2c.store.frame_store import FrameStore

    store, runs = evaluated
    out = runs[max_mm]
    fold = json.loads((out / "fold2.json").read_text())
    s = FrameStore.open(store)
    _, test_idx = s.split(2)
    pred = np.load(out / "fold2_joints.npy").astype(np.float64)  # saved as float32
    want_eval = _closed_form(pred, s.joints[test_idx], float(max_mm))
    assert fold["auc_max_mm"] == float(max_mm) and f"0 to {max_mm} mm" in fold["auc_definition"]
    assert fold["auc"] == pytest.approx(want_eval, abs=1e-6)
    assert fold["auc"] == pytest.approx(_integrated(pred, s.joints[test_idx], float(max_mm)), abs=1e-4)
    if max_mm == "500":
        assert 0.1 < fold["auc"] < 0.9  # not a trivial end of the range
    capsys.readouterr()

    argv = ["score", str(out / "results.txt"), "--dataset", "msra", "--gt", str(out / "results_gt.txt"),
            "--out", str(tmp_path / "score")]
    assert main(argv + ([] if max_mm == "80" else ["--max-mm", max_mm])) == 0
    printed = capsys.readouterr().out
    scored = json.loads((tmp_path / "score" / "score.json").read_text())
    f = scored["files"][0]
    pred_mm = _read_uvd_mm(out / "results.txt", MSRA.results_camera)
    gt_mm = _read_uvd_mm(out / "results_gt.txt", MSRA.results_camera)
    assert f["auc"] == pytest.approx(_closed_form(pred_mm, gt_mm, float(max_mm)), abs=1e-9)
    assert f["auc"] == pytest.approx(_integrated(pred_mm, gt_mm, float(max_mm)), abs=1e-4)
    assert f["auc"] == pytest.approx(fold["auc"], abs=2e-3)  # the same frames, through 3-decimal u v d files
    assert scored["auc_max_mm"] == f["auc_max_mm"] == float(max_mm)
    assert f"clip(1 - e / {max_mm}, 0, 1)" in scored["auc_definition"]
    # printed beside the mean and the median
    head, row = printed.splitlines()[1:3]
    assert head.split()[:4] == ["results", "mean", "mm", "median"] and f"AUC{max_mm}" in head.split()
    assert row.split()[1:4] == [f"{f['mean_error_mm']:.2f}", f"{f['median_error_mm']:.2f}", f"{f['auc']:.3f}"]


def test_evaluate_prints_the_auc_beside_mean_and_median(evaluated, capsys, tmp_path):
    from test_evaluate import tiny_config, tiny_model
    from fastv2c.nn.weights import save_safetensors

    store, _ = evaluated
    ckpt = tmp_path / "model.safetensors"
    save_safetensors(ckpt, tiny_model().state_dict(), tiny_config(2))
    assert main(["evaluate", str(ckpt), str(store), "--test-subject", "2", "--out", str(tmp_path / "e"),
                 "--backend", "numpy", "--skeletons", "0", "--max-mm", "50", "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    fold = json.loads((tmp_path / "e" / "fold2.json").read_text())
    head = lines[0].split()
    assert head[4:8] == ["mm", "median", "AUC50", "<=20mm"]
    assert lines[2].split()[3:6] == [f"{fold['mean_error_mm']:.2f}", f"{fold['median_error_mm']:.2f}",
                                     f"{fold['auc']:.3f}"]


@pytest.mark.parametrize("value", ["0", "-3", "nan", "inf", "lots"])
@pytest.mark.parametrize("command", ["score", "evaluate"])
def test_cli_refuses_a_bad_max_mm(command, value, capsys, tmp_path):
    argv = {"score": ["score", "r.txt", "--dataset", "msra", "--gt", "g.txt"],
            "evaluate": ["evaluate", "m.safetensors", "store", "--test-subject", "3"]}[command]
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path / "o"), "--max-mm", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"fastv2c {command}: error: argument --max-mm:" in err and repr(value) in err
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_score_files_refuses_a_bad_range_before_reading(tmp_path):
    with pytest.raises(ValueError, match="max_mm"):
        R.score_files(tmp_path / "missing.txt", tmp_path / "missing_gt.txt", "msra", auc_max_mm=math.nan)


# --- the all-folds table -------------------------------------------------------------------------

def _row(k, frames, auc, max_mm=80.0):
    row = {"test_subject": k, "frames_evaluated": frames, "mean_error_mm": 10.0 + k, "median_error_mm": 9.0,
           "success_at_mm": {"20": 0.5, "40": 0.8, "80": 1.0}, "ms_per_frame": 1.0, "ref_source": "com"}
    if auc is not None:
        row.update(auc=auc, auc_max_mm=max_mm)
    return row


def test_fold_table_has_an_auc_column_weighted_by_frames():
    table = F.format_table([_row(0, 100, 0.8), _row(1, 300, 0.4)]).splitlines()
    assert table[0].split()[6] == "AUC80"
    assert table[2].split()[5] == "0.800" and table[3].split()[5] == "0.400"
    assert table[-1].split()[4] == f"{(100 * 0.8 + 300 * 0.4) / 400:.3f}"  # mean over all frames


def test_fold_table_shows_no_auc_for_mixed_or_missing_ranges():
    for rows in ([_row(0, 10, 0.8), _row(1, 10, 0.4, max_mm=40.0)], [_row(0, 10, 0.8), _row(1, 10, None)]):
        table = F.format_table(rows).splitlines()
        assert table[0].split()[6] == "AUC"
        assert [line.split()[5] for line in table[2:4]] == ["-", "-"]
        assert F._overall_auc(rows) == {}


def test_resumed_fold_of_another_range_is_warned(tmp_path):
    path = tmp_path / "fold0.json"
    with pytest.warns(UserWarning, match="over 0..80 mm, not over 0..40 mm"):
        F._warn_other_auc_range(_row(0, 10, 0.5), path, 40.0)
    with pytest.warns(UserWarning, match="no AUC"):
        F._warn_other_auc_range(_row(0, 10, None), path, 80.0)
