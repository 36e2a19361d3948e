"""The demo's whole pipeline at toy size: generate synthetic fruit, train both networks, calibrate
the fusion weight, evaluate (tables, plots, results.json, BOP CSV) and predict from the CLI."""

import json
import logging
import pathlib
import re

import numpy as np
import pytest

from transpose_jax import config as config_lib
from transpose_jax import evaluate, metrics, predict, train

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    config = config_lib.load_config(
        CONFIGS / "fruit_synthetic.py",
        [
            f"data.root={root / 'data'}",
            "data.num_images=(12, 4, 4)",
            "data.render_size=(64, 64)",
            "data.image_size=(64, 64)",
            "data.batch_size=2",
            "data.max_objects=4",
            "data.num_points=64",
            "model.backbone_width=8",
            "model.d_model=32",
            "model.num_heads=2",
            "model.num_encoder_layers=1",
            "model.num_decoder_layers=2",
            "model.ffn_dim=64",
            "depth.backbone_width=8",
            "depth.fpn_dim=16",
            "depth.compressed_channels=8",
            "train.steps=6",
            "train.log_every=2",
            "train.eval_every=6",
            "train.checkpoint_every=3",
            "train.plot_every=3",
            "train.eval_batches=1",
            "optimizer.warmup_steps=1",
            "eval.batch_size=2",
            "eval.num_plot_frames=4",
        ],
    )
    workdir = root / "run"
    train.train(config, workdir)
    return config, workdir


@pytest.mark.slow
def test_training_writes_its_artefacts(run):
    _, workdir = run
    for name in ("metrics.jsonl", "config.json", "calibration.json", "models.json", "camera.json"):
        assert (workdir / name).is_file(), name
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert rows and all("loss" in r for r in rows if r.get("split", "train") == "train")
    calibration = json.loads((workdir / "calibration.json").read_text())
    # The demo fuses the depths along the patch centre's ray, one weight per fruit.
    assert calibration["fusion"] == "depth"
    assert len(calibration["w1"]) == 5 and all(0.0 <= w <= 1.0 for w in calibration["w1"])
    assert any((workdir / "plots").glob("*.png"))


@pytest.mark.slow
def test_evaluation_writes_tables_plots_and_results(run, caplog):
    config, workdir = run
    with caplog.at_level(logging.INFO, logger="transpose_jax.evaluate"):
        results = evaluate.evaluate(config, workdir, split="test")
    out = workdir / "eval_test"
    saved = json.loads((out / "results.json").read_text())
    # the refined tables say which fusion weights they are of
    assert re.fullmatch(r"calibration\.json \(fitted at step \d+\)", saved["refinement"]["source"])
    assert len(saved["refinement"]["w1"]) == len(saved["refinement"]["depth_offset"]) == 5
    assert "; refinement: calibration.json (fitted at step" in (out / "tables.md").read_text()
    for key in ("refined", "unrefined"):
        assert set(saved[key]) == {"classes", "class_mean", "pooled", "class_mean_interval"}
        for metric in evaluate.POSE_METRICS:
            assert 0.0 <= saved[key]["class_mean"][metric] <= 100.0
        for metric in evaluate.INTERVAL_METRICS:
            low, high = saved[key]["class_mean_interval"][metric]
            assert 0.0 <= low <= high <= 100.0
    assert set(saved["depth"]) == set(metrics.DEPTH_METRICS)
    assert saved["counts"]["images"] == 4 and saved["counts"]["objects"] > 0
    assert saved["counts"]["depth_images"] == 4
    # ADD / ADD-S over the BOP reader's 2,048 surface points, not the losses' data.num_points=64
    assert saved["counts"]["model_points"] == 2048
    assert results["counts"] == saved["counts"]
    for name in (
        "tables.md",
        "table_add.csv",
        "table_add_s.csv",
        "table_depth.csv",
        "bop_results.csv",
        "accuracy_curves.png",
        "overlays.png",
        "depth.png",
    ):
        assert (out / name).is_file(), name
    header = (out / "bop_results.csv").read_text().splitlines()[0]
    assert header == "scene_id,im_id,obj_id,score,R,t,time"
    assert "Table III" in (out / "tables.md").read_text()
    assert "95 % bootstrap interval" in (out / "tables.md").read_text()
    assert (
        "— from 4 images only, too few for the interval to mean much"
        in (out / "tables.md").read_text()
    )
    assert saved["counts"]["virtual_camera"] is False
    assert saved["counts"]["depth_max_m"] == config.depth.max_depth
    assert saved["counts"]["depth_crop"] is None
    info = json.loads((workdir / "models.json").read_text())
    flags = zip(info["names"], info["symmetric"], strict=True)
    assert saved["counts"]["symmetric_classes"] == [n for n, sym in flags if sym]
    said = ", ".join(saved["counts"]["symmetric_classes"]) or "none"
    assert f"scored as symmetric (ADD-S in ADD(-S)): {said}" in caplog.text
    # Through a training camera of three times the focal length (a third of the view), the
    # objects off the middle fall outside it: every object is still scored, those as misses,
    # and counted.
    camera_file = workdir / "camera.json"
    original = camera_file.read_text()
    narrow = json.loads(original)
    narrow["K"][0][0] *= 3.0
    narrow["K"][1][1] *= 3.0
    camera_file.write_text(json.dumps(narrow))
    virtual = config.copy_and_resolve_references()
    with virtual.unlocked():
        virtual.eval.virtual_camera = True
    try:
        seen = evaluate.evaluate(virtual, workdir, split="test")
    finally:
        camera_file.write_text(original)
    assert (workdir / "eval_test_virtual" / "results.json").is_file()
    counts = seen["counts"]
    assert counts["virtual_camera"] is True and counts["objects"] == results["counts"]["objects"]
    assert 0 < counts["outside_virtual_view"] < counts["objects"]
    assert counts["misses"] >= counts["outside_virtual_view"]
    assert "outside_virtual_view" not in results["counts"]


@pytest.mark.slow
def test_images_without_depth_in_range_are_left_out_of_table_i(run, tmp_path, caplog):
    """Ground truth beyond depth.max_depth everywhere (the synthetic fruit lie 0.3–1.2 m away):
    no depth row is NaN; those images are counted and named in the log. (A crop resize is
    replaced by fit, which leaves no object out.)"""
    config, workdir = run
    config = config.copy_and_resolve_references()
    with config.unlocked():
        config.depth.max_depth = 0.05
        config.data.resize_mode = "crop"
    with caplog.at_level(logging.INFO, logger="transpose_jax.evaluate"):
        results = evaluate.evaluate(config, workdir, split="test", max_images=2, out_dir=tmp_path)
    assert "evaluation resizes with data.resize_mode='fit', not 'crop'" in caplog.text
    assert results["depth"] == {} and results["counts"]["depth_images"] == 0
    assert "2 of 2 images with ground-truth depth have no pixel inside" in caplog.text
    assert not (tmp_path / "table_depth.csv").exists()
    assert not re.search(r"\bnan\b", (tmp_path / "tables.md").read_text(), re.IGNORECASE)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["detector", "depth"])
def test_a_run_of_one_network_evaluates(run, tmp_path, stage):
    """train.stage=detector: Tables II/III of t2 alone; depth (as configs/kitti_depth.py): Table I
    alone. The run holds that network of the demo's toy run (``train.steps=0`` assembles it, as
    the README joins runs, without compiling a train step of its own); the scores need not be
    good, only present."""
    config, workdir = run
    config = config.copy_and_resolve_references()
    with config.unlocked():
        config.train.update(stage=stage, steps=0, eval_every=0, **{f"init_{stage}": str(workdir)})
    train.train(config, tmp_path / "run")
    assert not (tmp_path / "run" / "calibration.json").exists()
    results = evaluate.evaluate(config, tmp_path / "run", split="test", max_images=2)
    out = tmp_path / "run" / "eval_test"
    tables = (out / "tables.md").read_text()
    # the figures say which checkpoint they are of: the step the run ended at, its own parameters
    assert results["checkpoint"] == {"step": 0, "parameters": "own"}
    assert tables.rstrip().endswith("Checkpoint step 0, parameters: the step's own")
    if stage == "detector":
        assert results["counts"]["refinement"] is False and results["depth"] == {}
        assert results["refined"]["class_mean"] == results["unrefined"]["class_mean"]
        assert "Table III" in tables and "Table I:" not in tables
        assert "the refined t is the regressed t2" in tables
        assert "depth fallbacks" not in tables and "Pose errors" in tables
        assert (out / "bop_results.csv").is_file() and (out / "overlays.png").is_file()
        assert not (out / "depth.png").exists()
    else:
        assert set(results) == {"depth", "counts", "checkpoint"}
        assert results["counts"]["depth_images"] == 2
        assert set(results["depth"]) == set(metrics.DEPTH_METRICS)
        assert "Table I:" in tables and "Table II" not in tables
        assert (out / "table_depth.csv").is_file() and (out / "depth.png").is_file()
        assert not (out / "bop_results.csv").exists() and not (out / "overlays.png").exists()
    # and predicts what it has (tests/test_predict.py checks the files)
    detect = predict.Predictor(config, tmp_path / "run", score_threshold=0.0)
    assert detect.networks == (stage,)
    image = np.full((64, 64, 3), 90, np.uint8)
    dets, depth = detect(image, np.array([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]]))
    assert (depth is None) == (stage == "detector") and bool(dets) == (stage == "detector")


@pytest.mark.slow
def test_predict_cli_on_a_test_image(run, tmp_path):
    config, workdir = run
    scene = next((pathlib.Path(config.data.root) / "test").iterdir())
    image = sorted((scene / "rgb").iterdir())[0]
    out = tmp_path / "pred"
    argv = ["--workdir", str(workdir), "--input", str(image), "--out", str(out)]
    argv += ["--intrinsics", str(scene / "scene_camera.json"), "--score-threshold", "0.0"]
    code = predict.main(argv)
    assert code == 0
    record = json.loads((out / f"{image.stem}.json").read_text())
    assert record["detections"], "threshold 0 keeps every query"
    det = record["detections"][0]
    assert {"class", "score", "box", "R", "quaternion", "t", "t1", "t2"} <= set(det)
    assert (out / f"{image.stem}_overlay.png").is_file()
    assert (out / f"{image.stem}_depth.png").is_file()


@pytest.mark.slow
def test_evaluation_scores_the_ground_truth_eval_min_visib_fract_keeps(run, tmp_path):
    """data.min_visib_fract filters the training targets only: the evaluation scores every
    ground-truth object unless eval.min_visib_fract asks otherwise; --max-images < 1 is refused."""
    from transpose_jax.data import pipeline

    config, workdir = run
    data = config.data.to_dict()
    every = sum(len(pipeline.build_dataset(data, "test")[i]["labels"]) for i in range(2))
    visible = sum(
        len(pipeline.build_dataset({**data, "min_visib_fract": 0.9}, "test")[i]["labels"])
        for i in range(2)
    )
    assert 0 < visible < every  # some test objects are occluded: the filter has work to do
    for key, expected in (("data", every), ("eval", visible)):
        c = config.copy_and_resolve_references()
        with c.unlocked():
            c[key].min_visib_fract = 0.9
        results = evaluate.evaluate(c, workdir, split="test", max_images=2, out_dir=tmp_path / key)
        assert results["counts"]["objects"] == expected, key
        assert results["counts"]["min_visib_fract"] == (0.9 if key == "eval" else 0.0)
    with pytest.raises(config_lib.ConfigError, match=r"--max-images=0: must be ≥ 1"):
        evaluate.evaluate(config, workdir, split="test", max_images=0)


@pytest.mark.slow
def test_a_non_finite_prediction_stops_the_evaluation_naming_the_image(run, tmp_path, monkeypatch):
    """A NaN in the depth map is not scored as a bad image (or left out as one without depth in
    range): bin/evaluate stops with exit status 1 and names the image and what is not finite."""
    import jax.numpy as jnp

    config, workdir = run
    make = predict.make_predict_fn

    def nan_depth(*args, **kwargs):
        fn = make(*args, **kwargs)

        def broken(*inputs):
            out = dict(fn(*inputs))
            out["depth"] = out["depth"].at[1, 2, 3].set(jnp.nan)  # the batch's second image
            return out

        return broken

    monkeypatch.setattr(predict, "make_predict_fn", nan_depth)
    with pytest.raises(evaluate.NonFinitePredictionError, match=r"depth at 1 pixels") as error:
        evaluate.evaluate(config, workdir, split="test", max_images=2, out_dir=tmp_path)
    from transpose_jax.data import pipeline

    second = pipeline.build_dataset(config.data.to_dict(), "test")[1]["id"]
    assert str(error.value).startswith(f"image {second}: the prediction is not finite")
    argv = ["--workdir", str(workdir), "--max-images", "2", "--out", str(tmp_path / "cli")]
    assert evaluate.main(argv) == 1


@pytest.mark.slow
def test_in_plane_rotation_reads_the_training_masks_and_keeps_the_labels(run):
    """data.augment.rotate needs the visible masks for its boxes: the BOP reader decodes them for
    the training split only (no mask PNG read elsewhere). Each training image's objects turn
    together: one rotation about the optical axis per image takes every R to R_z·R and t to
    R_z·t (tests/test_augment.py checks the pixels against the poses)."""
    from transpose_jax.data import pipeline

    config, _ = run
    data = {**config.data.to_dict(), "augment": {"rotate": 90.0}}
    train = pipeline.build_dataset(data, "train")
    assert "masks" in train[0] and "masks" not in pipeline.build_dataset(data, "test")[0]
    plain = pipeline.build_loader(train, config.data.to_dict(), train=True, num_threads=1)
    turned = pipeline.build_loader(train, data, train=True, num_threads=1)
    turns = 0
    with plain, turned:
        for a, b in zip(plain, turned, strict=False):
            assert a["id"] == b["id"]
            for i in range(len(a["id"])):
                before = {int(k): m for m, k in enumerate(a["labels"][i]) if a["valid"][i, m]}
                after = {int(k): m for m, k in enumerate(b["labels"][i]) if b["valid"][i, m]}
                # objects turned out of the image go, and with more objects than
                # data.max_objects the most visible are kept, which the turn may change
                both = sorted(set(after) & set(before))
                Rz = [b["R"][i, after[k]] @ a["R"][i, before[k]].T for k in both]
                for k, D in zip(both, Rz, strict=True):
                    np.testing.assert_allclose(D, Rz[0], atol=1e-4)  # one turn per image
                    np.testing.assert_allclose(D[2], [0, 0, 1], atol=1e-4)  # about the z axis
                    t = a["t"][i, before[k]]
                    np.testing.assert_allclose(b["t"][i, after[k]], D @ t, atol=1e-5)
                turns += bool(both) and not np.allclose(Rz[0], np.eye(3), atol=1e-3)
            if turns >= 6:
                break
    assert turns >= 6


@pytest.mark.slow
def test_a_hidden_object_is_scored_as_the_ycbv_toolbox_scores_it(run, tmp_path):
    """An annotated test object without a visible pixel is no target, yet the YCB-Video toolbox
    scores it against its class's detection (a miss when there is none): the evaluation counts
    every annotated object, as many as before one was hidden, and says how many were hidden."""
    import shutil

    from transpose_jax.data import pipeline

    config, workdir = run
    root = tmp_path / "data"
    shutil.copytree(config.data.root, root)
    info_path = sorted((root / "test").glob("*/scene_gt_info.json"))[0]
    info = json.loads(info_path.read_text())
    image = next(k for k, objects in info.items() if objects)
    info[image][0].update(visib_fract=0.0, bbox_visib=[-1, -1, -1, -1], px_count_visib=0)
    info_path.write_text(json.dumps(info))
    c = config.copy_and_resolve_references()
    with c.unlocked():
        c.data.root = str(root)
    test = pipeline.build_dataset(c.data.to_dict(), "test")
    visible = sum(len(test[i]["labels"]) for i in range(len(test)))
    hidden = sum(len(test[i]["hidden"]["labels"]) for i in range(len(test)))
    assert hidden >= 1
    plain = pipeline.build_dataset(config.data.to_dict(), "test")
    records = [plain[i] for i in range(len(plain))]
    annotated = sum(len(r["labels"]) + len(r["hidden"]["labels"]) for r in records)
    results = evaluate.evaluate(c, workdir, split="test", out_dir=tmp_path / "eval")
    assert results["counts"]["hidden_objects"] == hidden
    assert results["counts"]["objects"] == visible + hidden == annotated
