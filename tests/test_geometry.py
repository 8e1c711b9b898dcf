"""One geometry (camera, cube, grid, margin) from the store or the checkpoint to every stage.

An NYU store (cube 300 mm, 640 x 480 camera) and an ICVL store (cube 250 mm, its own camera) go through
a tiny training run, an evaluation and the live loop; each stage must have used the store's cube and
camera, not MSRA's 200 mm and 320 x 240. Configs and manifests that lack a key (written before it
existed) take their data set's value.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from fastv2c.datasets import ICVL, MSRA, NYU, get_dataset
from fastv2c.spec import GRID, MARGIN, Intrinsics, VoxelGrid

TINY_GRID = 16


# --- the value itself -----------------------------------------------------------------------------

def test_geometry_round_trips_through_the_config_keys_and_changes_grid_only():
    from fastv2c.spec import Geometry
    g = Geometry(NYU.intrinsics, VoxelGrid(cube_mm=300.0, grid=TINY_GRID, margin=2))
    assert g.to_config() == {"grid": TINY_GRID, "cube_mm": 300.0, "margin": 2,
                             "intrinsics": {"fx": 588.036865, "fy": 587.075073, "cx": 320.0, "cy": 240.0,
                                            "width": 640, "height": 480}}
    assert Geometry.from_config(g.to_config()) == g
    assert json.loads(json.dumps(g.to_config())) == g.to_config()  # plain JSON, as a checkpoint stores it
    wider = g.with_grid(GRID)
    assert (wider.cube_mm, wider.grid.grid, wider.grid.margin, wider.intrinsics) == (300.0, GRID, 2, NYU.intrinsics)
    assert g.with_grid(8, 0).grid.margin == 0


def test_geometry_refuses_what_is_not_a_camera_or_a_grid():
    from fastv2c.spec import Geometry
    with pytest.raises(TypeError, match="Geometry.intrinsics must be an Intrinsics"):
        Geometry({"fx": 1.0}, VoxelGrid())
    with pytest.raises(TypeError, match="Geometry.grid must be a VoxelGrid"):
        Geometry(NYU.intrinsics, 88)
    with pytest.raises(ValueError, match=r"config\['intrinsics'\] must be a dict"):
        Geometry.from_config({"intrinsics": [1, 2, 3]})
    with pytest.raises(ValueError, match=r"config\['intrinsics'\] .* is not a camera"):
        Geometry.from_config({"intrinsics": {"fx": 1.0, "focal": 2.0}})
    with pytest.raises(ValueError, match="VoxelGrid.cube_mm must be positive"):
        Geometry.from_config({"cube_mm": -1.0})


@pytest.mark.parametrize("info", [MSRA, NYU, ICVL], ids=lambda d: d.name)
def test_a_config_without_the_geometry_keys_takes_its_data_sets(info):
    """What the consumers read (runtime.pipeline, used by both estimators and evaluate): an old config's gaps
    are its data set's camera and cube, not MSRA's camera (and not a KeyError for the cube)."""
    from fastv2c.runtime.pipeline import grid_from_config, intrinsics_from_config
    config = {"dataset": info.name, "grid": TINY_GRID, "margin": 2}
    assert grid_from_config(config) == VoxelGrid(cube_mm=info.cube_mm, grid=TINY_GRID, margin=2)
    assert intrinsics_from_config(config) == info.intrinsics
    assert grid_from_config({"dataset": info.name}) == VoxelGrid(info.cube_mm, GRID, MARGIN)


def test_the_trainer_without_a_geometry_takes_its_data_sets_not_200_mm(tmp_path):
    """In-memory training (no store) on NYU used to record a 200 mm cube and MSRA's camera."""
    from fastv2c.train.config import TrainConfig
    from fastv2c.train.trainer import Trainer
    cfg = TrainConfig(store="memory", test_subject=1, out=str(tmp_path / "run"), grid=TINY_GRID, device="cpu",
                      progress=False)
    trainer = Trainer(cfg, [None], dataset=NYU)
    assert trainer.config["cube_mm"] == 300.0 and trainer.config["intrinsics"] == NYU.geometry().to_config()["intrinsics"]
    assert trainer.grid == VoxelGrid(cube_mm=300.0, grid=TINY_GRID, margin=cfg.margin)
    # the keywords of before keep working and replace the camera and the cube
    old = Trainer(cfg, [None], dataset=NYU, cube_mm=250.0, intrinsics=ICVL.intrinsics)
    assert (old.config["cube_mm"], old.intrinsics, old.grid.grid) == (250.0, ICVL.intrinsics, TINY_GRID)


def test_the_live_pipeline_on_a_config_without_a_cube_takes_its_data_sets_not_200_mm():
    from fastv2c.live.loop import LivePipeline
    from fastv2c.nn.model import FastV2CNet
    model = FastV2CNet(grid=TINY_GRID, joints=NYU.joints).eval()
    config = {"dataset": "nyu", "grid": TINY_GRID, "margin": 2, "joints": NYU.joints, "head": "dense"}
    pipe = LivePipeline(model, config, device="cpu", network="torch", network_threads=torch.get_num_threads())
    assert pipe.cube_mm == 300.0 and pipe.tracker.cube_mm == 300.0
    cam = Intrinsics(fx=475.0, fy=475.0, cx=320.0, cy=240.0, width=640, height=480)
    est = pipe.estimator(cam)
    assert est.grid == VoxelGrid(cube_mm=300.0, grid=TINY_GRID, margin=2) and est.intrinsics == cam


# --- NYU and ICVL stores through every stage -------------------------------------------------------

@pytest.fixture(scope="module", params=["nyu", "icvl"])
def layout_store(request, tmp_path_factory):
    """A tiny synthetic tree of the layout and its store (24 frames; the test set is group 1)."""
    pytest.importorskip("scipy", reason="NYU's joint_data.mat needs SciPy (the test extra has it)")
    from fastv2c.store import preprocess
    from fastv2c.synth import SynthOptions, generate_layout
    fmt = request.param
    root = tmp_path_factory.mktemp(fmt)
    generate_layout(root / "tree", fmt, SynthOptions(frames_per_sequence=3), workers=1,
                                  progress=False, subjects=[0, 1], gestures=[0, 1, 2, 3])
    return fmt, preprocess(root / "tree", root / "store", dataset=fmt, workers=1, progress=False, backend="cpp")


def test_train_evaluate_and_live_each_use_the_stores_cube_and_camera(layout_store, tmp_path):
    from fastv2c.eval.evaluate import evaluate_fold
    from fastv2c.live.loop import LivePipeline, run_live
    from fastv2c.live.sources import SyntheticSource
    from fastv2c.nn.weights import load_model
    from fastv2c.train.config import TrainConfig
    from fastv2c.train.trainer import train

    fmt, store = layout_store
    info = get_dataset(fmt)
    assert info.cube_mm != 200.0  # the point of the test: not MSRA's cube
    cfg = TrainConfig(store=str(store), test_subject=1, out=str(tmp_path / "run"), grid=TINY_GRID, epochs=1,
                      batch_size=4, max_steps=2, device="cpu", eval_frames=4, progress=False, augment=None)
    result = train(cfg)
    _, config = load_model(result.weights)
    assert config["cube_mm"] == info.cube_mm and Intrinsics(**config["intrinsics"]) == info.intrinsics  # training

    fold = evaluate_fold(result.weights, store, 1, out_dir=tmp_path / "eval", backend="cpp", max_frames=4,
                         progress=False, skeletons=0)
    recorded = json.loads((tmp_path / "eval" / "fold1.json").read_text())
    assert fold["cube_mm"] == recorded["cube_mm"] == info.cube_mm and recorded["grid"] == TINY_GRID  # evaluation

    pipe = LivePipeline.from_checkpoint(result.weights, device="cpu", network="torch", smooth=False,
                                        network_threads=torch.get_num_threads())
    source = SyntheticSource(info.intrinsics, gestures=[0], frames_per_gesture=3)
    summary = run_live(source, pipe)
    assert summary["frames"] == 3 and summary["found"] >= 1
    assert pipe.tracker.cube_mm == info.cube_mm  # the live loop's segmentation
    (est,) = pipe._estimators.values()  # the one camera the loop saw
    assert est.grid == VoxelGrid(cube_mm=info.cube_mm, grid=TINY_GRID, margin=cfg.margin)
    assert est.intrinsics == info.intrinsics


def test_a_manifest_without_cube_and_camera_opens_with_its_data_sets(layout_store, tmp_path):
    """A store written before the manifest held the cube and camera still opens, with its data set's."""
    from fastv2c.store import FrameStore
    fmt, store = layout_store
    old = tmp_path / "old_store"
    shutil.copytree(store, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["cube_mm"], manifest["intrinsics"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    with FrameStore.open(old) as s:
        info = get_dataset(fmt)
        assert (s.cube_mm, s.intrinsics) == (info.cube_mm, info.intrinsics)
        assert s.geometry == info.geometry()
