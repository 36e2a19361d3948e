"""The YCB-Video protocol: detection picking, per-object errors and the per-class summary, on the
real YCB-Video frames (ground truth as predictions gives 100; known offsets give known ADD)."""

import json
import logging
import pathlib
import re

import numpy as np
import pytest

from transpose_jax import eval_outputs, evaluate, metrics, run_files
from transpose_jax.config import ConfigError, load_config
from transpose_jax.data import pipeline, resize
from transpose_jax.data.ycbv import YCBVideo

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_pick_detections_takes_the_best_query_of_the_class():
    labels_gt = np.array([[0, 2, 1]])
    valid = np.array([[True, True, False]])
    labels_pred = np.array([[0, 1, 0, 1]])
    scores = np.array([[0.3, 0.9, 0.8, 0.1]])
    np.testing.assert_array_equal(
        evaluate.pick_detections(labels_gt, valid, labels_pred, scores), [[2, -1, -1]]
    )
    # eval.score_threshold: below it a query is no candidate, and the object is missed.
    np.testing.assert_array_equal(
        evaluate.pick_detections(labels_gt, valid, labels_pred, scores, min_score=0.85),
        [[-1, -1, -1]],
    )
    np.testing.assert_array_equal(
        evaluate.pick_detections(labels_gt, valid, labels_pred, scores, min_score=0.8),
        [[2, -1, -1]],
    )


def test_table_i_over_a_kitti_crop_of_the_camera_image():
    """eval.depth_crop: Garg's crop (rows from 40.8 % of the image's height) leaves out an error
    in its top third; pixels the prediction does not cover (a crop resize's overhang) take no
    part either."""
    gt = np.ones((100, 200))  # m; tiny's depth.max_depth is 2 m
    covered = np.ones((100, 200), bool)
    pred = gt.copy()
    pred[:30] = 1.5  # wrong above row 30 of 100: outside the crop
    config = load_config(REPO / "configs" / "tiny.py", ["eval.depth_crop=garg"])
    cropped = evaluate._depth_errors(gt, pred, covered, config)
    assert float(cropped["abs_rel"]) == 0.0
    whole = evaluate._depth_errors(gt, pred, covered, load_config(REPO / "configs" / "tiny.py"))
    assert float(whole["abs_rel"]) == pytest.approx(0.15)  # 30 % of the pixels off by 50 %
    pred[45] = 1.5  # inside it
    assert float(evaluate._depth_errors(gt, pred, covered, config)["abs_rel"]) > 0
    covered[45] = False  # not covered: out again
    assert float(evaluate._depth_errors(gt, pred, covered, config)["abs_rel"]) == 0.0


def test_pick_detections_shares_out_instances_of_one_class():
    """Two apples and one banana: the two best apple queries go one to each apple (the nearer
    translation), the weak third apple query to none; the banana keeps its best query."""
    labels_gt = np.array([[0, 0, 1]])
    valid = np.ones((1, 3), bool)
    t_gt = np.array([[[0.0, 0, 1], [0.3, 0, 1], [0, 0.2, 1]]])
    labels_pred = np.array([[0, 0, 1, 0, 1]])
    scores = np.array([[0.9, 0.8, 0.7, 0.2, 0.3]])
    t_pred = np.array([[[0.31, 0, 1], [0.01, 0, 1], [0, 0.2, 1], [0, 0, 1], [0, 0, 0]]])
    picked = evaluate.pick_detections(labels_gt, valid, labels_pred, scores, t_gt, t_pred)
    np.testing.assert_array_equal(picked, [[1, 0, 2]])
    no_t = evaluate.pick_detections(labels_gt, valid, labels_pred, scores)
    np.testing.assert_array_equal(no_t, [[0, 1, 2]])
    one_query = evaluate.pick_detections(labels_gt, valid, np.array([[0, 1]]),
                                         np.array([[0.5, 0.5]]))  # fmt: skip
    assert sorted(one_query[0, :2].tolist()) == [-1, 0] and one_query[0, 2] == 1


def test_instances_of_one_class_are_paired_by_t2_in_both_tables():
    """Two apples whose refined t would swap the pairing that t2 gives: bin/evaluate pairs by
    t2, so the refined and unrefined tables score the same detections."""
    batch = dict(labels=np.array([[0, 0]]), valid=np.ones((1, 2), bool),
                 t=np.array([[[0.0, 0, 1], [0.1, 0, 1]]]))  # fmt: skip
    out = dict(labels=np.array([[0, 0]]), scores=np.array([[0.9, 0.8]]),
               t2=np.array([[[0.0, 0, 1], [0.1, 0, 1]]]),
               t=np.array([[[0.1, 0, 1], [0.0, 0, 1]]]))  # fmt: skip
    np.testing.assert_array_equal(evaluate.pick_batch(batch, out, 0.0), [[0, 1]])


def test_a_non_finite_prediction_is_named_not_a_crash_or_a_miss():
    """Two apples, one query's t2 NaN: the pairing (scipy refuses NaN costs) still pairs it, and
    _check_finite names the image. All scores NaN (NaN logits): no query passes any threshold,
    so every object would be a silent miss; _check_finite names the image instead."""
    batch = dict(id=["000048/000001"], labels=np.array([[0, 0]]), valid=np.ones((1, 2), bool),
                 t=np.array([[[0.0, 0, 1], [0.1, 0, 1]]]))  # fmt: skip
    t = np.tile([0.1, 0, 1.0], (1, 3, 1))
    finite = dict(labels=np.zeros((1, 3), int), scores=np.array([[0.9, 0.8, 0.1]]),
                  R=np.tile(np.eye(3), (1, 3, 1, 1)), t=t, t1=t, t2=t)  # fmt: skip
    out = {k: v.astype(float) for k, v in finite.items()}
    out["t2"][0, 0] = np.nan
    pick = evaluate.pick_batch(batch, out, 0.0)
    assert sorted(pick[0].tolist()) == [0, 1]
    with pytest.raises(evaluate.NonFinitePredictionError, match=r"000048/000001.*t2 of query 0"):
        evaluate._check_finite(batch, out, 1, pick)
    out = dict(finite, scores=np.full((1, 3), np.nan))
    pick = evaluate.pick_batch(batch, out, 0.0)
    assert (pick == -1).all()  # what the tables would have scored: two misses
    with pytest.raises(evaluate.NonFinitePredictionError, match="scores of 3 queries"):
        evaluate._check_finite(batch, out, 1, pick)
    evaluate._check_finite(batch, finite, 1, evaluate.pick_batch(batch, finite, 0.0))
    # a t1 of no valid depth (a box at the border, on invalid depth) is NaN by design and t
    # falls back to t2: scored, not refused; a NaN t1 flagged valid is refused
    t1 = finite["t1"].copy()
    t1[0, 0] = np.nan
    fallback = dict(finite, t1=t1, t1_valid=np.array([[False, True, True]]))
    evaluate._check_finite(batch, fallback, 1, evaluate.pick_batch(batch, fallback, 0.0))
    claimed = dict(fallback, t1_valid=np.ones((1, 3), bool))
    with pytest.raises(evaluate.NonFinitePredictionError, match="t1 of query 0"):
        evaluate._check_finite(batch, claimed, 1, evaluate.pick_batch(batch, claimed, 0.0))


def test_overlays_draw_the_detection_scored_for_each_object(monkeypatch, tmp_path):
    """Two apples and a banana: both apples' paired queries are drawn (not the best apple query
    alone), and the banana's query, below eval.score_threshold (a miss), is not."""
    from transpose_jax import eval_plots

    drawn = []

    def record(image, dets, K, info):
        drawn.append(sorted((d["label"], d["score"]) for d in dets))
        return image

    monkeypatch.setattr(eval_plots, "draw_overlay", record)
    batch = dict(id=["a/1"], image=np.zeros((1, 8, 8, 3), np.float32), mask=np.ones((1, 8, 8)),
                 K=np.eye(3)[None], depth=np.zeros((1, 8, 8)), labels=np.array([[0, 0, 1, 0]]),
                 valid=np.array([[True, True, True, False]]),
                 t=np.array([[[0.0, 0, 1], [0.1, 0, 1], [0, 0.1, 1], [0, 0, 0]]]))  # fmt: skip
    out = dict(labels=np.array([[0, 0, 1]]), scores=np.array([[0.9, 0.8, 0.3]]),
               boxes=np.zeros((1, 3, 4)), R=np.tile(np.eye(3), (1, 3, 1, 1)),
               t=batch["t"][:, :3], t2=batch["t"][:, :3])  # fmt: skip
    pick = evaluate.pick_batch(batch, out, 0.5)
    np.testing.assert_array_equal(pick, [[0, 1, -1, -1]])
    sample = evaluate._sample(batch, out, 0, None, pick[0])
    models = dict(names=["apple", "banana"], points=np.random.default_rng(0).normal(size=(2, 9, 3)))
    eval_plots.overlay_grid(tmp_path / "o.png", [sample], models)
    assert drawn == [[(0, 0.8), (0, 0.9)]]


def test_result_files_are_strict_json_with_null_for_figures_of_no_object(tmp_path):
    """Class b's every object is missed: its rotation figures have no object. results.json
    and the table JSON hold null there (strict JSON), not the NaN token json.dumps writes."""
    n = 4
    rows = dict(
        image=np.arange(n), id=np.array([f"000001/{i:06d}" for i in range(n)]),
        label=np.array([0, 0, 1, 1]), R_gt=np.stack([np.eye(3)] * n), R=np.stack([np.eye(3)] * n),
        t_gt=np.tile([0.0, 0, 0.5], (n, 1)), t=np.tile([0.0, 0, 0.5], (n, 1)),
        t2=np.tile([0.0, 0, 0.5], (n, 1)), t1=np.tile([0.0, 0, 0.5], (n, 1)),
        t1_valid=np.ones(n, bool), hit=np.array([True, True, False, False]),
        score=np.array([0.9, 0.9, 0.0, 0.0]), time=np.full(n, 0.01),
    )  # fmt: skip
    models = dict(names=["a", "b"], symmetric=np.array([False, False]),
                  diameter=np.array([0.1, 0.1]),
                  points=np.random.default_rng(0).normal(size=(2, 20, 3)) * 0.02)  # fmt: skip
    results = evaluate._results(rows, models, [], n_images=n, fps=5.0)
    assert np.isnan(results["refined"]["classes"]["b"]["mean_rot_deg"])

    class Reader:
        obj_ids = None

    eval_outputs.write_all(tmp_path / "bop", results, rows, models, [], Reader())
    (tmp_path / "ycbv").mkdir()
    out = tmp_path / "bop"

    def refuse(token):
        raise AssertionError(f"{token} in a JSON file")

    saved = json.loads((out / "results.json").read_text(), parse_constant=refuse)
    b = saved["refined"]["classes"]["b"]
    assert b["mean_rot_deg"] is None and b["add_auc"] == 0.0 and b["misses"] == 2
    for name in ("table_add.json", "table_add_s.json"):
        json.loads((out / name).read_text(), parse_constant=refuse)
    assert (out / "bop_results.csv").read_text().count("\n") == 1 + 2  # header, 2 hits

    class OriginalLayout(Reader):
        bop_model_frame = False  # as YCBVideo: poses in points.xyz's frame, not BOP's

    assert YCBVideo.bop_model_frame is False
    eval_outputs.write_all(tmp_path / "ycbv", results, rows, models, [], OriginalLayout())
    assert (tmp_path / "ycbv" / "results.json").is_file()
    assert not (tmp_path / "ycbv" / "bop_results.csv").exists()
    # written again over an earlier evaluation: its outputs this one does not write are
    # removed (they would pass for this one's), the user's own files in the folder stay
    (out / "traces" / "gone.png").write_bytes(b"")
    (out / "table_depth.csv").write_text("stale")
    (out / "my_scores.txt").write_text("the BOP toolkit's")
    (out / "checkpoints").mkdir()  # --out a run folder: nothing of it is touched
    models["names"] = ["apple/red", "b"]  # a class name with a path separator
    eval_outputs.write_all(out, results, rows, models, [], Reader())
    assert not (out / "table_depth.csv").exists() and not (out / "traces" / "gone.png").exists()
    assert [p.name for p in (out / "traces").iterdir()] == ["apple_red.png"]
    assert (out / "my_scores.txt").read_text() == "the BOP toolkit's"
    assert (out / "checkpoints").is_dir()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]  # whole files only
    # a file is refused before the evaluation runs
    with pytest.raises(ConfigError, match=r"--out .*my_scores\.txt: a file, not a folder"):
        eval_outputs.check_out_dir(out / "my_scores.txt", "--out")
    eval_outputs.check_out_dir(out, "--out")
    # under a file, or a folder named as an output: failed after the whole evaluation
    with pytest.raises(ConfigError, match=r"--out .*my_scores\.txt/sub: lies under .*my_scores"):
        eval_outputs.check_out_dir(out / "my_scores.txt" / "sub", "--out")
    (tmp_path / "other" / "results.json").mkdir(parents=True)
    with pytest.raises(ConfigError, match=r"holds folders where the evaluation writes files: "
                       r"results\.json"):  # fmt: skip
        eval_outputs.check_out_dir(tmp_path / "other", "--out")


@pytest.fixture(scope="module")
def ycbv_objects(shared_data):
    ds = YCBVideo(
        shared_data / "ycbv_carlocolizzi",
        classes=shared_data / "ycbv_densefusion_config" / "dataset_config" / "classes.txt",
    )
    recs = [ds[i] for i in range(len(ds))]
    labels = np.concatenate([r["labels"] for r in recs])
    R = np.concatenate([r["R"] for r in recs])
    t = np.concatenate([r["t"] for r in recs])
    models = dict(ds.models)
    return labels, R, t, models


def test_ground_truth_as_prediction_scores_100(ycbv_objects):
    labels, R, t, models = ycbv_objects
    hit = np.ones(len(labels), bool)
    errs = evaluate.pose_errors(R, t, R, t, labels, hit, np.asarray(models["points"]))
    assert np.abs(errs["add"]).max() < 1e-6 and np.abs(errs["add_s"]).max() < 1e-6
    summary = evaluate.summarise(errs, labels, models)
    assert len(summary["classes"]) == len(np.unique(labels)) > 10
    for group in [*summary["classes"].values(), summary["class_mean"], summary["pooled"]]:
        for k in evaluate.POSE_METRICS:
            assert group[k] == pytest.approx(100.0), k


def test_known_offsets_give_known_add_and_auc(ycbv_objects):
    labels, R, t, models = ycbv_objects
    n = len(labels)
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    k = n // 2
    offset = np.where(np.arange(n) < k, 0.02, 0.06)
    hit = np.ones(n, bool)
    errs = evaluate.pose_errors(R, t, R, t + offset[:, None] * direction, labels, hit,
                                np.asarray(models["points"]))  # fmt: skip
    np.testing.assert_allclose(errs["add"], offset, atol=1e-6)
    assert (errs["add_s"] <= offset + 1e-6).all()
    np.testing.assert_allclose(errs["trans"], offset, atol=1e-6)
    np.testing.assert_allclose(errs["rot_deg"], 0.0, atol=0.05)
    # VOC-style area by hand: steps at 0.02 (accuracy 1/n), 0.06 ((k+1)/n) and 0.1 (1).
    expected = (0.02 / n + 0.04 * (k + 1) / n + 0.04) / 0.1 * 100
    summary = evaluate.summarise(errs, labels, models)
    assert summary["pooled"]["add_auc"] == pytest.approx(expected, rel=1e-6)


def test_add_or_add_s_takes_add_s_for_symmetric_classes_and_01d_a_tenth_of_the_diameter():
    """Class a (symmetric) and b (not), each half its objects 5 mm off, half 20 mm off and turned
    30°: ADD(-S) is each class's ADD-S or ADD, and the 0.1d accuracy counts it below a tenth of
    the 10 cm diameter."""
    rng = np.random.default_rng(1)
    points = rng.normal(size=(2, 200, 3)) * 0.02
    labels = np.repeat([0, 1], 4)
    offset = np.tile([0.005, 0.005, 0.02, 0.02], 2)
    R = np.stack([np.eye(3)] * 8)
    R_pred = np.stack([rot_x(a) for a in np.tile([0.0, 0.0, 30.0, 30.0], 2)])
    t = np.tile([0.0, 0.0, 0.5], (8, 1))
    t_pred = t + offset[:, None] * np.array([1.0, 0.0, 0.0])
    errs = evaluate.pose_errors(R, t, R_pred, t_pred, labels, np.ones(8, bool), points)
    assert (errs["add_s"][2:4] < errs["add"][2:4] - 1e-3).all()  # the turn: ADD-S < ADD
    models = dict(names=["a", "b"], symmetric=[True, False], diameter=[0.1, 0.1])
    summary = evaluate.summarise(errs, labels, models)
    a, b = summary["classes"]["a"], summary["classes"]["b"]
    assert a["add_or_add_s_auc"] == pytest.approx(a["add_s_auc"]) != pytest.approx(a["add_auc"])
    assert b["add_or_add_s_auc"] == pytest.approx(b["add_auc"]) != pytest.approx(b["add_s_auc"])
    # Within 1 cm: b's ADD for the 5 mm objects only; a's ADD-S for all (its closest points).
    assert (errs["add"][[4, 5]] < 0.01).all() and (errs["add"][[6, 7]] > 0.01).all()
    assert (errs["add_s"][:4] < 0.01).all()
    assert (b["add_01d"], a["add_01d"]) == (pytest.approx(50.0), pytest.approx(100.0))
    assert summary["pooled"]["add_or_add_s_auc"] == pytest.approx(
        metrics.pose_auc(np.where(labels == 0, errs["add_s"], errs["add"]))
    )


def test_misses_count_as_failures(ycbv_objects):
    labels, R, t, models = ycbv_objects
    hit = np.arange(len(labels)) % 2 == 0
    errs = evaluate.pose_errors(R, t, R, t, labels, hit, np.asarray(models["points"]))
    assert np.isinf(errs["add"][~hit]).all() and np.isinf(errs["add_s"][~hit]).all()
    summary = evaluate.summarise(errs, labels, models)
    assert summary["pooled"]["misses"] == int((~hit).sum())
    # Exact errors score 100 up to the threshold: the AUC is the share of objects found.
    assert summary["pooled"]["add_auc"] == pytest.approx(100 * hit.mean())
    for c, name in enumerate(models["names"]):
        if name in summary["classes"]:
            expected = 100 * hit[labels == c].mean()
            assert summary["classes"][name]["add_auc"] == pytest.approx(expected), name
    low, high = summary["class_mean_interval"]["add_auc"]
    assert low < summary["class_mean"]["add_auc"] < high
    images = np.arange(len(labels)) // 3
    by_image = evaluate.summarise(errs, labels, models, images=images)["class_mean_interval"]
    expected = metrics.class_mean_auc_interval(errs["add"], labels, images=images)
    np.testing.assert_allclose(by_image["add_auc"], expected)
    assert by_image["add_auc"] != [low, high]


def rot_x(degrees):
    a = np.radians(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_rotation_spread_tells_a_half_turn_from_chance():
    """Class 0: half its objects 10° off, half turned over (170°): mean 90° as at chance, median
    and shares tell them apart. Class 1: 40°, 100° and a miss (left out of the spread)."""
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2, 50, 3)) * 0.03
    angles = np.array([10, 10, 170, 170, 40, 100, 0.0])
    labels = np.array([0, 0, 0, 0, 1, 1, 1])
    hit = np.array([True] * 6 + [False])
    R = np.stack([np.eye(3)] * len(labels))
    R_pred = np.stack([rot_x(a) for a in angles])
    t = np.tile([0.0, 0.0, 0.5], (len(labels), 1))
    errs = evaluate.pose_errors(R, t, R_pred, t, labels, hit, points)
    models = dict(names=["a", "b"], symmetric=[False, False], diameter=[0.1, 0.1])
    summary = evaluate.summarise(errs, labels, models)
    a, b = summary["classes"]["a"], summary["classes"]["b"]
    assert a["mean_rot_deg"] == pytest.approx(90.0, abs=1e-3)
    assert a["median_rot_deg"] == pytest.approx(90.0, abs=1e-3)  # the two modes' midpoint
    assert (a["rot_below_15deg"], a["rot_below_30deg"], a["rot_above_150deg"]) == (50, 50, 50)
    assert b["median_rot_deg"] == pytest.approx(70.0, abs=1e-3) and b["misses"] == 1
    assert (b["rot_below_30deg"], b["rot_above_150deg"]) == (0, 0)
    assert summary["pooled"]["rot_above_150deg"] == pytest.approx(200 / 6)
    results = {"refined": summary, "unrefined": summary}
    headers, body = eval_outputs.error_table(results)
    assert [row[0] for row in body] == ["a", "b", "all objects (pooled)"]
    assert body[0][headers.index("> 150° (%)")] == 50
    # A class with every object missed has no rotation figures: a dash in the table, not nan.
    missed = evaluate.summarise(
        evaluate.pose_errors(R, t, R_pred, t, labels, labels == 0, points), labels, models
    )
    assert np.isnan(missed["classes"]["b"]["median_rot_deg"])
    text = eval_outputs._table(*eval_outputs.error_table({"refined": missed, "unrefined": missed}))
    assert "nan" not in text and "| b | – | – |" in text


def test_a_subset_of_the_images_writes_the_readers_bop_object_ids(tmp_path):
    class Reader:  # a BOP reader of obj_ids 5 and 8 (LM-O style, not 1..C)
        def __init__(self):
            self.models, self.obj_ids = dict(names=["cat", "duck"]), [5, 8]

        def __len__(self):
            return 3

    rows = dict(
        hit=np.array([True]), id=np.array(["000002/000048"]), label=np.array([1]),
        score=np.array([0.9]), R=np.eye(3)[None], t=np.array([[0.1, 0.0, 0.5]]),
        time=np.array([0.02]),
    )  # fmt: skip
    line = eval_outputs._bop_csv(rows, evaluate._Subset(Reader(), 2)).splitlines()[1].split(",")
    assert line[:3] == ["2", "48", "8"] and line[5] == "100.000 0.000 500.000"


def test_results_score_the_refined_t_and_the_regressed_t2_apart():
    """The refined tables read ``t``, the unrefined ones ``t2``; misses and depth fallbacks
    (t1 invalid, so t = t2) are counted."""
    rng = np.random.default_rng(2)
    n = 6
    t_gt = np.tile([0.0, 0.0, 0.6], (n, 1))
    along_x = np.array([1.0, 0.0, 0.0])
    rows = dict(
        image=np.arange(n) // 2, label=np.zeros(n, np.int64), R_gt=np.stack([np.eye(3)] * n),
        R=np.stack([np.eye(3)] * n), t_gt=t_gt, t=t_gt + 0.004 * along_x, t2=t_gt + 0.03 * along_x,
        hit=np.arange(n) < 5, t1_valid=np.arange(n) != 2,
    )  # fmt: skip
    models = dict(names=["a"], symmetric=[False], diameter=[0.1],
                  points=rng.normal(size=(1, 50, 3)) * 0.02)  # fmt: skip
    results = evaluate._results(rows, models, [], n_images=3, fps=10.0)
    refined, unrefined = results["refined"]["errors"], results["unrefined"]["errors"]
    np.testing.assert_allclose(refined["trans"][:5], 0.004, atol=1e-9)
    np.testing.assert_allclose(unrefined["trans"][:5], 0.03, atol=1e-9)
    # 5 of 6 found, every one 4 mm (refined) or 3 cm (unrefined) off: ADD is that offset.
    for key, e in (("refined", 0.004), ("unrefined", 0.03)):
        expected = metrics.pose_auc(np.array([e] * 5 + [np.inf]))
        assert results[key]["pooled"]["add_auc"] == pytest.approx(expected, rel=1e-5), key
    assert results["counts"] == dict(images=3, objects=6, misses=1, t1_fallbacks=1,
                                     frames_per_second=10.0)  # fmt: skip


@pytest.mark.parametrize("mode", ["fit", "crop"])
def test_depth_is_scored_against_the_records_own_ground_truth(mode):
    """The quarter-resolution output of a resized input goes back to the camera's pixels: a
    prediction that is the ground truth's own (linear) field scores ~0 there, whatever the
    padding holds; the intrinsics swapped, it does not. A crop covers part of the image."""
    hw, K = (100, 180), np.array([[150.0, 0, 89.5], [0, 150.0, 49.5], [0, 0, 1]])
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(float)

    def field(u, v):
        return 1.0 + 0.002 * u + 0.001 * v  # m, inside tiny's depth.max_depth of 2 m

    record = dict(id="r", image=np.zeros((*hw, 3), np.uint8), depth=field(u, v).astype("f4"),
                  K=K, labels=np.zeros(0, int), R=np.zeros((0, 3, 3)), t=np.zeros((0, 3)),
                  boxes=np.zeros((0, 4)), visib_fract=np.zeros(0))  # fmt: skip
    out, (rh, rw) = resize.resize(record, (64, 96), mode)
    K_out = resize.scale_intrinsics(out["K"], 0.25, 0.25)  # the depth network's stride 4
    yq, xq = np.mgrid[0:16, 0:24].astype(float)
    # each output cell's centre, back through K_out to the record's pixel it shows
    uq = (xq - K_out[0, 2]) / K_out[0, 0] * K[0, 0] + K[0, 2]
    vq = (yq - K_out[1, 2]) / K_out[1, 1] * K[1, 1] + K[1, 2]
    depth = field(uq, vq).astype(np.float32)
    depth[int(np.ceil(rh / 4)) :] = 99.0  # output cells wholly over the padding
    depth[:, int(np.ceil(rw / 4)) :] = 99.0
    config = load_config(REPO / "configs" / "tiny.py")
    errs, share = evaluate.native_depth_errors(depth, out["K"], (64, 96), record["depth"], K,
                                               config)  # fmt: skip
    assert float(errs["abs_rel"]) < 2e-3 and float(errs["a1"]) == 1.0
    assert (share == 1.0) == (mode == "fit") and share > 0.5
    swapped, _ = evaluate.native_depth_errors(depth, K, (64, 96), record["depth"], out["K"],
                                              config)  # fmt: skip
    assert not float(swapped["abs_rel"]) < 2e-3


def test_add_in_blocks_equals_one_call(monkeypatch):
    """ADD over more poses than a block: the blocks (the last one padded) give each pose's own
    error, as one call over all of them does."""
    rng = np.random.default_rng(0)
    n, points = 11, rng.normal(size=(2, 50, 3)) * 0.05
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2 * n)])
    R *= np.sign(np.linalg.det(R))[:, None, None]  # rotations, det +1
    t = rng.normal(size=(2 * n, 3)) * 0.1 + [0, 0, 1]
    labels = rng.integers(0, 2, n)
    want = np.asarray(metrics.add(R[:n], t[:n], R[n:], t[n:], points[labels]))
    monkeypatch.setattr(evaluate, "ADD_BLOCK", 4)  # 11 poses: blocks of 4, 4 and 3 (+1 padding)
    got = evaluate._add_in_blocks(R[:n], t[:n], R[n:], t[n:], points, labels)
    np.testing.assert_allclose(got, want, rtol=1e-5)


def _stand_in_predict_fn(detector, depth, **_):
    """Every query the identity rotation 0.7 m ahead, classes in turn; depth 0.7 m everywhere."""

    def fn(variables, image, K, mask):
        b, h, w, _ = image.shape
        t = np.tile(np.float32([0.0, 0.0, 0.7]), (b, 6, 1))
        out = dict(scores=np.full((b, 6), 0.9, np.float32),
                   labels=np.tile(np.arange(6) % 5, (b, 1)).astype(np.int32),
                   boxes=np.tile(np.float32([0, 0, 10, 10]), (b, 6, 1)),
                   R=np.tile(np.eye(3, dtype=np.float32), (b, 6, 1, 1)),
                   quaternion=np.tile(np.float32([1, 0, 0, 0]), (b, 6, 1)), t=t, t1=t, t2=t,
                   t1_valid=np.ones((b, 6), bool))  # fmt: skip
        if depth is not None:
            out["depth"] = np.full((b, h // 4, w // 4), 0.7, np.float32)
        return out

    return fn


def test_counts_name_what_the_tables_leave_out(tmp_path, monkeypatch, caplog):
    """An image without ground-truth depth and a class without a test object were left out of
    Table I and the class means silently; results.json now counts both, with the threshold the
    detections passed. Stand-in networks (no compile) on a generated 64x64 BOP dataset."""
    import cv2

    from transpose_jax import eval_plots
    from transpose_jax.data import synthetic

    root = synthetic.generate(tmp_path / "data", num_images=6, image_size=(64, 64), seed=3,
                              objects_per_image=(1, 2), split_fractions=(0.34, 0.33, 0.33),
                              progress=False)  # fmt: skip
    depth_files = sorted((root / "test").glob("*/depth/*.png"))
    assert len(depth_files) == 2
    cv2.imwrite(str(depth_files[0]), np.zeros((64, 64), np.uint16))
    config = load_config(REPO / "configs" / "tiny.py", ["data.dataset=bop", f"data.root={root}",
                         "train.stage=both", "eval.score_threshold=0.25"])  # fmt: skip
    steps = []

    def load_run(cfg, workdir, step):
        steps.append(step)
        whose = "average" if cfg.eval.use_ema else "own"
        return {}, run_files.RestoredCheckpoint(step=step, parameters=whose)

    monkeypatch.setattr(evaluate, "load_run", load_run)
    monkeypatch.setattr(evaluate.predict, "make_predict_fn", _stand_in_predict_fn)
    monkeypatch.setattr(eval_plots, "write_plots", lambda *a, **k: [])
    with caplog.at_level("WARNING", logger="transpose_jax.evaluate"):
        results = evaluate.evaluate(config, tmp_path / "run", split="test", step=7)
    # bin/evaluate --step 7: that checkpoint, its results beside the newest one's, not over them
    assert steps == [7] and (tmp_path / "run" / "eval_test_step7" / "results.json").is_file()
    # which checkpoint and whose parameters the figures are of: in results.json and the tables
    saved = json.loads((tmp_path / "run" / "eval_test_step7" / "results.json").read_text())
    assert saved["checkpoint"] == {"step": 7, "parameters": "average"}
    tables = (tmp_path / "run" / "eval_test_step7" / "tables.md").read_text()
    assert tables.rstrip().endswith("Checkpoint step 7, parameters: their moving average "
                                    "(optimizer.ema_decay)")  # fmt: skip
    # and a run's step's own parameters beside those of their average (eval.use_ema=False)
    settings = ["data.dataset=bop", f"data.root={root}", "train.stage=both"]
    raw = load_config(REPO / "configs" / "tiny.py",
                      [*settings, "optimizer.ema_decay=0.9", "eval.use_ema=False"])  # fmt: skip
    evaluate.evaluate(raw, tmp_path / "run", split="test", step=7)
    saved = json.loads((tmp_path / "run" / "eval_test_step7_raw" / "results.json").read_text())
    assert saved["checkpoint"] == {"step": 7, "parameters": "own"}
    depth_only = dict(depth={k: 0.1 for k in metrics.DEPTH_METRICS},
                      counts=dict(images=2, frames_per_second=3.0),
                      checkpoint=saved["checkpoint"])  # fmt: skip
    assert eval_outputs.format_tables(depth_only).endswith(
        "Checkpoint step 7, parameters: the step's own"
    )
    counts = results["counts"]
    assert counts["images"] == 2 and counts["depth_images"] == 1
    assert counts["depth_images_without_gt"] == 1 and counts["score_threshold"] == 0.25
    present = set(results["refined"]["classes"])
    assert len(present) < 5 and sorted(counts["classes_absent"]) == sorted(
        {"apple", "avocado", "banana", "lemon", "orange"} - present
    )
    text = caplog.text
    assert "1 of 2 images have no ground-truth depth pixel" in text
    assert f"{5 - len(present)} of 5 classes have no ground-truth object" in text
    monkeypatch.setattr(evaluate.jax, "process_count", lambda: 2)
    with pytest.raises(ConfigError, match="evaluate runs in one process, this is process 0 of 2"):
        evaluate.evaluate(config, tmp_path / "run", split="test", out_dir=tmp_path / "e2")
    monkeypatch.undo()
    newest = run_files.RestoredCheckpoint(step=0, parameters="own")
    monkeypatch.setattr(evaluate, "load_run", lambda config, workdir, step: ({}, newest))
    # a split folder without images: one error naming it, not the loader's traceback
    (root / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"split 'empty' of config.data.root=.* has no images"):
        evaluate.evaluate(config, tmp_path / "run", split="empty", out_dir=tmp_path / "e3")
    # a run trained on the classes in another order: every output would score another object
    from transpose_jax.data import pipeline

    models = pipeline.build_dataset(config.data.to_dict(), "test").models
    names = list(models["names"])
    run_files.save_model_info(tmp_path / "run", {**models, "names": names[::-1]})
    message = re.escape(f"models.json: the run's detector was trained on the classes "
                        f"{names[::-1]}, the 'test' split's data has {names}")  # fmt: skip
    with pytest.raises(ConfigError, match=message):
        evaluate.evaluate(config, tmp_path / "run", split="test", out_dir=tmp_path / "e4")


def test_hidden_objects_take_the_best_free_detection_of_their_class():
    """YCB-Video toolbox: an object -meta.mat lists but no pixel shows is scored against the
    detection of its class: the best-scoring query of that class the visible objects did not
    take (above the score threshold), else a miss; two hidden objects never share one."""
    labels_pred = np.array([0, 1, 1, 2, 1])
    scores = np.array([0.9, 0.8, 0.6, 0.2, 0.7])
    taken = np.array([1, -1])  # the visible class-1 object took query 1
    got = evaluate.pick_hidden(np.array([1, 1, 1, 2, 0]), labels_pred, scores, taken, 0.3)
    np.testing.assert_array_equal(got, [4, 2, -1, -1, 0])  # class 2 scores below 0.3
    assert evaluate.pick_hidden(np.zeros(0, np.int64), labels_pred, scores, taken).shape == (0,)


def test_pose_errors_add_s_goes_from_each_ground_truth_point_to_the_nearest_prediction():
    """ADD-S (Hinterstoisser et al. 2012; bop_toolkit's ``adi``) is not symmetric in its two
    clouds: the mean over the ground truth's points of the distance to the nearest estimated
    point, checked against a cKDTree over the estimate (float64)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(300, 3)) * [0.05, 0.03, 0.08]
    Rg = Rotation.random(6, random_state=1).as_matrix()
    tg = np.array([0.0, 0.0, 0.9]) + rng.normal(size=(6, 3)) * 0.1
    Rp = (
        Rotation.from_matrix(Rg) * Rotation.from_rotvec(rng.normal(size=(6, 3)) * 0.3)
    ).as_matrix()
    tp = tg + rng.normal(size=(6, 3)) * 0.03
    expected = [
        cKDTree(pts @ c.T + d).query(pts @ a.T + b)[0].mean()
        for a, b, c, d in zip(Rg, tg, Rp, tp, strict=True)
    ]
    errors = evaluate.pose_errors(Rg, tg, Rp, tp, np.zeros(6, int), np.ones(6, bool), pts[None])
    np.testing.assert_allclose(errors["add_s"], expected, rtol=1e-5)


def _flat_errors(add: np.ndarray) -> dict[str, np.ndarray]:
    return dict(add=add, add_s=add, rot_deg=np.zeros(len(add)), trans=np.zeros(len(add)))


def test_class_mean_is_the_mean_of_the_class_figures_not_the_pooled_one():
    """Table II/III's class mean weighs every class alike: class a finds 9 of its 10 objects
    exactly (AUC 90), class b its 1 (AUC 100): class mean 95, pooled 100 · 10 / 11."""
    add = np.r_[np.zeros(9), np.inf, 0.0]
    labels = np.r_[np.zeros(10, int), 1]
    models = dict(names=["a", "b"], symmetric=[False, False], diameter=[0.1, 0.1])
    s = evaluate.summarise(_flat_errors(add), labels, models)
    assert s["class_mean"]["add_auc"] == pytest.approx(95.0)
    assert s["pooled"]["add_auc"] == pytest.approx(100 * 10 / 11)


def test_add_01d_takes_each_objects_own_class_diameter():
    """<0.1d: an error of 15 mm is within a tenth of a 0.2 m object, not of a 0.1 m one."""
    labels = np.array([0, 0, 1, 1])
    models = dict(names=["small", "big"], symmetric=[False, False], diameter=[0.1, 0.2])
    s = evaluate.summarise(_flat_errors(np.full(4, 0.015)), labels, models)
    assert s["classes"]["small"]["add_01d"] == 0.0 and s["classes"]["big"]["add_01d"] == 100.0


def test_bop_results_write_R_row_major_and_t_in_millimetres(tmp_path):
    """The BOP challenge format reads R row-major: a turn that is not its own transpose, read
    back from the CSV, is the one written."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    rows = dict(hit=np.array([True]), id=np.array(["000002/000048"]), label=np.array([0]),
                score=np.array([0.9]), R=R[None], t=np.array([[0.1, 0.0, 0.5]]),
                time=np.array([0.02]))  # fmt: skip
    line = eval_outputs._bop_csv(rows, object()).splitlines()[1].split(",")
    assert line[:3] == ["2", "48", "1"]
    np.testing.assert_allclose(np.array(line[4].split(), float).reshape(3, 3), R, atol=1e-6)
    np.testing.assert_allclose(np.array(line[5].split(), float), [100.0, 0.0, 500.0])


def test_bin_evaluate_step_scores_that_checkpoint(tmp_path, monkeypatch):
    """``--step N`` reaches the evaluation (the run's config.json read as without it)."""
    (tmp_path / "config.json").write_text(load_config(REPO / "configs" / "tiny.py").to_json())
    calls = []
    monkeypatch.setattr(evaluate, "evaluate", lambda config, workdir, **kw: calls.append(kw))
    assert evaluate.main(["--workdir", str(tmp_path), "--step", "40", "--split", "val"]) == 0
    assert calls == [dict(split="val", max_images=None, out_dir=None, step=40)]


def test_a_split_of_another_camera_is_warned_about(tmp_path, caplog):
    """A test split whose cameras have another focal length at the network input than the
    run's training images is scored at a focal length the run did not learn: warned, with the
    factor; one of the same camera is not; a run without camera.json is not checked."""
    K_train = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    records = [dict(K=K_train * [[s], [s], [1]], image=np.zeros((48, 64, 3), np.uint8))
               for s in (1.0, 1.0, 0.5)]  # fmt: skip
    data_cfg = dict(image_size=(48, 64), resize_mode="fit")
    with caplog.at_level(logging.WARNING, logger="transpose_jax.evaluate"):
        evaluate._check_cameras(tmp_path, records, data_cfg, "test", "fit")  # no camera.json
        run_files.save_camera_info(tmp_path, K_train[None], (48, 64))
        evaluate._check_cameras(tmp_path, records[:2], data_cfg, "test", "fit")
        assert not caplog.records
        evaluate._check_cameras(tmp_path, records, data_cfg, "test", "fit")
    assert len(caplog.records) == 1
    assert re.search(r"split 'test': its cameras' focal length at the network input is up to "
                     r"0.50 times the 100.0 px .* about 2.00 times the true ones",
                     caplog.records[0].getMessage())  # fmt: skip
    # fx 10 % up, fy 9 % down: the focal length (√(fx·fy)) about the same, the pixels not
    caplog.clear()
    stretched = [dict(K=K_train * [[1.1], [1 / 1.1], [1]], image=records[0]["image"])]
    with caplog.at_level(logging.WARNING, logger="transpose_jax.evaluate"):
        evaluate._check_cameras(tmp_path, stretched, data_cfg, "test", "fit")
    assert len(caplog.records) == 1 and caplog.records[0].getMessage().startswith(
        "split 'test': its cameras' pixel aspect fx/fy at the network input is up to 1.21 times "
        "that of the images the run trained on"
    )
    # trained with data.resize_mode='crop' (640x480 covering 128x128: fx 600 -> 160), scored
    # through 'fit' (fx 120): warned, as the evaluation feeds fx 120 to the network
    K_wide = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    wide = [dict(K=K_wide, image=np.zeros((480, 640, 3), np.uint8))]
    crop = dict(image_size=(128, 128), resize_mode="crop")
    (Ks, windows) = pipeline.sample_cameras(wide, crop)
    run_files.save_camera_info(tmp_path, Ks, (128, 128), windows)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.evaluate"):
        evaluate._check_cameras(tmp_path, wide, crop, "test", "crop")
        assert not caplog.records
        evaluate._check_cameras(tmp_path, wide, crop, "test", "fit")
    assert "up to 0.75 times" in caplog.records[0].getMessage()


def test_depth_under_the_virtual_camera_scores_its_window_only():
    """Training images 480x480 fitted into a 120x160 input fill a (120, 120) window; a 640x480
    test image seen through that camera fills it too, the rest padding. Table I scored the
    padding's prediction over the image pixels beyond the window (87.5 % covered where the warp
    keeps 75 %): abs_rel 0.154 for a prediction exact inside the window."""
    K_train = np.array([[600.0, 0, 239.5], [0, 600.0, 239.5], [0, 0, 1]])
    Ks, windows = pipeline.sample_cameras(
        [dict(K=K_train, image=np.zeros((480, 480, 3), np.uint8))],
        dict(image_size=(120, 160), resize_mode="fit"),
    )
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    gt = np.full((480, 640), 1.0, np.float32)
    record = dict(id="a", image=np.zeros((480, 640, 3), np.uint8), depth=gt, K=K,
                  labels=np.zeros(0, int), R=np.zeros((0, 3, 3)), t=np.zeros((0, 3)),
                  boxes=np.zeros((0, 4)), visib_fract=np.zeros(0))  # fmt: skip
    window = tuple(int(v) for v in windows[0])
    out, _ = resize.resize(record, (120, 160), camera=Ks[0], window=window)
    pred = np.full((30, 40), 5.0, np.float32)  # the quarter-resolution depth map
    pred[:, :30] = 1.0  # exact over the window's 30 columns, anything over the padding
    cfg = load_config(REPO / "configs" / "tiny.py")
    errs, share = evaluate.native_depth_errors(pred, out["K"], (120, 160), gt, K, cfg, window)
    assert window == (120, 120) and share == pytest.approx(0.75, abs=0.01)
    assert float(errs["abs_rel"]) == pytest.approx(0.0, abs=1e-6)
    _, whole = evaluate.native_depth_errors(pred, out["K"], (120, 160), gt, K, cfg)
    assert whole == pytest.approx(0.875, abs=0.01)  # what the padding gave before


@pytest.mark.parametrize("split", ["../fruit2/test", "", "/data/test"])
def test_a_split_that_is_a_path_is_refused(tmp_path, capsys, split):
    """--split ../other/test read another folder and wrote eval_../other/test; "" scored the
    default split silently."""
    from transpose_jax import evaluate

    with pytest.raises(SystemExit) as e:
        evaluate.main(["--config", str(REPO / "configs" / "tiny.py"), "--workdir",
                       str(tmp_path / "run"), "--split", split])  # fmt: skip
    assert e.value.code == 2
    assert f"--split {split!r}: a split's name (test, val, train_real:44-47), not a path" in (
        capsys.readouterr().err
    )
