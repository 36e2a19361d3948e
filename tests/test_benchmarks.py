"""benchmarks/: the PyTorch reference computes what the JAX model computes, and run.py's table.

The reference (``benchmarks/torch_reference.py``) is only worth timing if it is the same work: a
tiny TransPose in torch, converted to Flax variables by name with ``convert.convert_state_dict``,
must give the JAX model's outputs, the same detection loss (matching included) and the same
gradients. The table test feeds ``run.build_table`` made-up figures; the scripts' flags are
checked before anything runs; ``run.py --smoke`` (slow) and the three cheapest areas with
``--quick`` run for real, so that a change of the package's API cannot break them silently.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import common  # noqa: E402
import run  # noqa: E402

TINY = dict(
    num_classes=3, num_queries=5, backbone_depth=50, backbone_width=8, d_model=32, num_heads=4,
    num_encoder_layers=1, num_decoder_layers=2, ffn_dim=64, dropout=0.0,
)  # fmt: skip
IMAGE_HW = (64, 96)


@pytest.fixture(scope="module")
def pair():
    """(torch model, JAX module, converted variables, batch, models) for the tiny TransPose."""
    torch = pytest.importorskip("torch", reason="the PyTorch reference needs torch (convert extra)")
    import torch_reference as tr

    from transpose_jax import convert
    from transpose_jax.models.detector import TransPose

    torch.manual_seed(0)
    torch_model = tr.TransPose(**TINY).eval()
    jax_model = TransPose(**TINY)
    reference = jax.eval_shape(
        lambda: jax_model.init(jax.random.key(0), jnp.zeros((1, *IMAGE_HW, 3)), None)
    )
    state = {k: v.detach().numpy() for k, v in torch_model.state_dict().items()}
    variables, reinitialised = convert.convert_state_dict(
        state, reference, prefixes={"backbone": convert.DETR_BACKBONE}
    )
    assert reinitialised == []  # every JAX parameter has its torch counterpart, by name
    batch, models = common.synthetic_batch(
        2, IMAGE_HW, num_classes=3, max_objects=4, objects=2, num_points=50, seed=3
    )
    return torch_model, jax_model, variables, batch, models


def _jax_loss_and_grad(jax_model, batch, models):
    """One jitted call: ((loss, (terms, outputs)), gradients) of the JAX model on ``batch``."""
    from transpose_jax import losses
    from transpose_jax.config import default_config

    config = default_config()
    targets = {k: batch[k] for k in ("labels", "boxes", "R", "t", "valid")}

    def loss(variables):
        out = jax_model.apply(variables, batch["image"], batch["mask"])
        total, terms = losses.detection_loss(
            out, targets, models, matcher=config.matcher.to_dict(), loss=config.loss.to_dict()
        )
        return total, (terms, out)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def test_reference_matches_the_jax_model(pair):
    import torch
    import torch_reference as tr

    torch_model, jax_model, variables, batch, models = pair
    tbatch = tr.to_torch_batch(batch)
    tmodels = {k: torch.from_numpy(v) for k, v in models.items()}
    out = torch_model(tbatch["image"], tbatch["mask"])  # [L, B, Q, ...]
    (jtotal, (jterms, jout)), grads = _jax_loss_and_grad(jax_model, batch, models)(variables)
    for key in ("logits", "boxes", "R", "t"):
        assert out[key].shape[1:] == jout[key].shape
        np.testing.assert_allclose(out[key][-1].detach().numpy(), jout[key], atol=2e-5)
        np.testing.assert_allclose(out[key][:-1].detach().numpy(), jout["aux"][key], atol=2e-5)

    total, terms = tr.detection_loss(out, tbatch, tmodels)
    np.testing.assert_allclose(float(total.detach()), float(jtotal), rtol=1e-5)
    for name in ("class", "patch", "pose"):
        np.testing.assert_allclose(float(terms[name]), float(jterms[name]), rtol=1e-5)

    total.backward()  # gradients agree too: the reference times the same backward pass
    conv = torch_model.backbone[0].body.layer3[0].conv2.weight.grad.numpy().transpose(2, 3, 1, 0)
    jconv = grads["params"]["backbone"]["layer3_0"]["conv2"]["kernel"]
    np.testing.assert_allclose(conv, jconv, rtol=1e-3, atol=1e-6 * np.abs(conv).max())
    head = torch_model.rotation_embed.layers[0].weight.grad.numpy().T
    jhead = grads["params"]["rotation_embed"]["layers_0"]["kernel"]
    np.testing.assert_allclose(head, jhead, rtol=1e-3, atol=1e-6 * np.abs(head).max())


def test_reference_train_step_freezes_the_stem_and_layer1(pair):
    import torch
    import torch_reference as tr

    torch_model, *_, batch, models = pair
    model = tr.TransPose(**TINY)
    model.load_state_dict(torch_model.state_dict())
    step = tr.TrainStep(model)
    tmodels = {k: torch.from_numpy(v) for k, v in models.items()}
    before = {k: v.clone() for k, v in model.state_dict().items()}
    loss = step(tr.to_torch_batch(batch), tmodels)
    after = model.state_dict()
    assert np.isfinite(loss)
    # Every tensor of the stem (conv1, bn1) and of layer1 keeps its value, as the JAX side's
    # frozen_patterns (test_resnet) keep theirs; the rest of the backbone and the heads train.
    stem_and_layer1 = tuple(f"backbone.0.body.{name}." for name in ("conv1", "bn1", "layer1"))
    frozen = [key for key in before if key.startswith(stem_and_layer1)]
    assert {"backbone.0.body.conv1.weight", "backbone.0.body.layer1.2.conv3.weight"} <= set(frozen)
    for key in frozen:
        assert torch.equal(before[key], after[key]), key
    for key in ("backbone.0.body.layer2.0.conv1.weight", "class_embed.weight"):
        assert not torch.equal(before[key], after[key]), key


def test_build_table_orders_units_and_checks_targets():
    figures = {
        "models_resnet50_320x240_forward_s": 0.31,
        "train_step_demo_b2_320x240_jax_s": 1.5,
        "train_step_demo_b2_320x240_torch_s": 1.8,
        "train_step_demo_b2_320x240_vs_torch_ratio": 1.2,
        "train_step_demo_b2_320x240_gflops": 40.0,
        "backbone_forward_demo_b2_320x240_gflops": 130.0,
        "matching_share_demo_b2_320x240": 0.05,
        "matmul_peak_gflops": 200.0,
        "pipeline_b8_640x480_images_per_s": 3.0,
    }
    run.add_peak_fractions(figures)
    assert figures["train_step_vs_torch_ratio"] == 1.2
    assert figures["train_step_demo_b2_320x240_peak_fraction"] == pytest.approx(0.2)
    assert figures["backbone_forward_demo_b2_320x240_peak_fraction"] == pytest.approx(0.65)
    table = run.build_table(figures)
    lines = table.splitlines()
    assert lines[0].split() == ["figure", "value", "unit", "target"]
    rows = {line.split()[0]: line for line in lines[2:]}
    assert set(rows) == set(figures)
    # the suite's own figures come before the areas'
    assert lines[-1].startswith("models_resnet50_320x240_forward_s")
    assert "1/s" in rows["pipeline_b8_640x480_images_per_s"]
    assert rows["train_step_vs_torch_ratio"].rstrip().endswith(">= 1 ok")
    assert rows["train_step_demo_b2_320x240_peak_fraction"].rstrip().endswith(">= 0.4 MISSED")
    assert rows["matching_share_demo_b2_320x240"].rstrip().endswith("<= 0.03 MISSED")
    assert rows["backbone_forward_demo_b2_320x240_peak_fraction"].rstrip().endswith("ok")
    # a fraction the worker measured against a peak beside it is kept, and checked
    paired = {**figures, "backbone_forward_demo_b2_320x240_peak_fraction": 0.55}
    run.add_peak_fractions(paired)
    assert paired["backbone_forward_demo_b2_320x240_peak_fraction"] == 0.55
    rows = {line.split()[0]: line for line in run.build_table(paired).splitlines()[2:]}
    assert rows["backbone_forward_demo_b2_320x240_peak_fraction"].rstrip().endswith("MISSED")


def test_synthetic_batch_layout():
    batch, models = common.synthetic_batch(3, (32, 48), num_classes=5, max_objects=6, objects=2)
    assert batch["image"].shape == (3, 32, 48, 3) and batch["mask"].all()
    assert batch["labels"].shape == (3, 6) and batch["labels"].max() < 5
    assert batch["valid"].sum(1).tolist() == [2, 2, 2]
    R = batch["R"]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)  # fmt: skip
    assert models["points"].shape == (5, 500, 3) and models["symmetric"].any()
    with pytest.raises(ValueError, match="objects=7"):
        common.synthetic_batch(1, (32, 32), max_objects=6, objects=7)


def test_worker_protocol_reports_failures(tmp_path):
    args = run.build_parser().parse_args(["--areas", "does_not_exist"])
    with pytest.raises(SystemExit, match="does_not_exist"):
        run.run_areas(args, {}, [])


def test_rotation_chance_levels_of_a_sphere():
    """A random rotation moves a sphere's points by 4r/3 on average (the mean distance between two
    uniform points of a sphere of radius r) and leaves its surface in place (ADD-S = 0)."""
    import rotation_chance

    rng = np.random.default_rng(0)
    r = 0.03
    points = rng.normal(size=(1000, 3))
    points *= r / np.linalg.norm(points, axis=1, keepdims=True)
    add_auc, adds_auc, mean_add = rotation_chance.chance_levels(points, num_poses=2000, seed=0)
    np.testing.assert_allclose(mean_add, 4 * r / 3, rtol=0.03)
    assert adds_auc > 97.0  # nearest-point distances of a 1,000-point sampling, ~1 mm
    # Every error is below 2r = 6 cm < 10 cm, so the AUC is 1 − mean / 10 cm = 60 %.
    np.testing.assert_allclose(add_auc, 100 * (1 - mean_add / 0.1), atol=0.5)
    np.testing.assert_allclose(add_auc, 60.0, atol=2.0)


def test_half_turns_undo_the_axis_the_estimator_confuses(tmp_path):
    """Half the predictions exact, half turned by 180° about the model's x axis: undoing the x
    half turn gives 100, the y and z ones do not; the CSV is read in mm and paired by class and
    nearest translation."""
    import half_turns
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 40
    points = rng.normal(size=(200, 3)) * [0.04, 0.05, 0.03]
    R = Rotation.random(n, random_state=1).as_matrix()
    t = np.tile([0.0, 0.0, 0.6], (n, 1)) + rng.normal(size=(n, 3)) * 0.1
    R_pred = np.where((np.arange(n) % 2 == 0)[:, None, None], R, R @ half_turns.HALF_TURNS["x"])
    r = half_turns.undone_half_turns(R, t, R_pred, t, points)
    assert r["turned_over"] == 50.0 and r["measured"] < 70.0
    assert r["undone_x"] == pytest.approx(100.0)
    assert r["undone_y"] < 70.0 and r["undone_z"] < 70.0
    # Two apples in one image: each prediction pairs with the apple nearer its translation.
    scene = tmp_path / "test" / "000000"
    scene.mkdir(parents=True)
    gts = [dict(obj_id=1, cam_R_m2c=np.eye(3).ravel().tolist(), cam_t_m2c=[0.0, 0.0, z])
           for z in (500.0, 900.0)]  # fmt: skip
    (scene / "scene_gt.json").write_text(json.dumps({"0": gts}))
    csv_path = tmp_path / "bop_results.csv"
    csv_path.write_text(
        "scene_id,im_id,obj_id,score,R,t,time\n"
        f"0,0,1,0.9,{' '.join(['1', '0', '0', '0', '1', '0', '0', '0', '1'])},0 0 880,1\n"
        f"0,0,1,0.8,{' '.join(['1', '0', '0', '0', '-1', '0', '0', '0', '-1'])},0 0 510,1\n"
    )
    paired = common.pair_with_ground_truth(common.read_bop_results(csv_path), scene.parent)
    np.testing.assert_allclose(paired[1]["t_gt"][:, 2], [0.9, 0.5])
    np.testing.assert_allclose(paired[1]["t_pred"][:, 2], [0.88, 0.51])
    assert half_turns.undone_half_turns(**paired[1], points=points)["undone_x"] > 80.0


def test_spin_axis_splits_the_errors_about_a_class_axis():
    """``E = S·T`` exactly, ``T`` about the axis and ``S`` about an axis perpendicular to it;
    predictions off by turns about the model's x axis alone: the errors' axis is x with all of
    ``Σ θ²``, their twist about z is 0 and their swing the turn itself, so putting the axis (z)
    or the x turn right gives 100 and putting the spin about z right changes nothing."""
    import spin_axis
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 60
    a = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    E = Rotation.random(n, random_state=2).as_matrix()
    S, T = spin_axis.swing_twist(E, a)
    np.testing.assert_allclose(S @ T, E, atol=1e-9)
    np.testing.assert_allclose(T @ a, np.tile(a, (n, 1)), atol=1e-9)
    np.testing.assert_allclose(Rotation.from_matrix(S).as_rotvec() @ a, 0.0, atol=1e-9)

    points = rng.normal(size=(300, 3)) * [0.04, 0.04, 0.03]
    R = Rotation.random(n, random_state=3).as_matrix()
    t = np.tile([0.0, 0.0, 0.6], (n, 1))
    angles = rng.uniform(20.0, 120.0, n)
    E_x = Rotation.from_rotvec(np.radians(angles)[:, None] * [1.0, 0.0, 0.0]).as_matrix()
    r = spin_axis.spin_errors(R, t, R @ E_x, t, points, axis=np.array([0.0, 0.0, 1.0]))
    assert abs(r["error_axis"][0]) > 0.999 and r["error_axis_share"] > 0.999
    assert r["twist"] < 1e-6
    assert r["swing"] == pytest.approx(np.median(angles), abs=1e-3)
    assert r["rotation"] == pytest.approx(np.median(angles), abs=1e-3)
    assert r["measured"] < 90.0
    assert r["spin_right"] == pytest.approx(r["measured"])
    assert r["axis_right"] == pytest.approx(100.0) and r["error_axis_right"] == pytest.approx(100.0)

    # The class axes: the orange's two spots lie on z, the avocado's symmetry axis is z, a class
    # without either takes its model's longest extent.
    assert np.abs(spin_axis.class_axis("orange", {}, points)[0]) @ [0, 0, 1] > 0.999
    info = {"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}]}
    np.testing.assert_allclose(spin_axis.class_axis("avocado", info, points)[0], [0, 0, 1])
    long_x = rng.normal(size=(500, 3)) * [0.1, 0.02, 0.01]
    axis, source = spin_axis.class_axis("mug", {}, long_x)
    assert source == "principal" and abs(axis[0]) > 0.99


def test_rotation_chance_with_a_pose_prior(tmp_path):
    """Drawn from the dataset's rotations: a split where a class always has the same rotation
    gives a perfect chance level; two rotations 180° apart about z put half the pairs at the
    rotated distance (for points on the unit circle in z = 0, 2 m: beyond 10 cm, AUC 50 %)."""
    import rotation_chance

    scene = tmp_path / "test" / "000000"
    scene.mkdir(parents=True)
    flip = np.diag([-1.0, -1.0, 1.0])
    gt = {
        "0": [{"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500]}],
        "1": [
            {"obj_id": 1, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500]},
            {"obj_id": 2, "cam_R_m2c": flip.ravel().tolist(), "cam_t_m2c": [0, 0, 500]},
        ],
        "2": [{"obj_id": 2, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500]}],
    }
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    same, two = rotation_chance.gt_rotations(tmp_path, "test", [1, 2])
    assert same.shape == (2, 3, 3) and two.shape == (2, 3, 3)
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    points = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], 1)
    add_auc, adds_auc, mean_add = rotation_chance.chance_levels(points, 1000, 0, same)
    assert (add_auc, adds_auc, mean_add) == (100.0, 100.0, 0.0)
    add_auc, _, mean_add = rotation_chance.chance_levels(points, 4000, 0, two)
    np.testing.assert_allclose(add_auc, 50.0, atol=2.5)
    np.testing.assert_allclose(mean_add, 1.0, atol=0.05)  # half the pairs 2 m apart


def test_rotation_ceiling_counts_the_unseen_symmetric_turns():
    """Points on a circle of radius r about z: a continuous symmetry about z leaves the spin to
    chance (mean ADD 4r/π, every error < 2r < 10 cm, so AUC = 1 − mean / 10 cm); a 180° turn
    about z half the time gives errors 0 or 2r (AUC 50 + 50·(1 − 2r / 10 cm)); none gives 100."""
    import rotation_chance

    r = 0.03
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    points = np.stack([r * np.cos(angle), r * np.sin(angle), np.zeros_like(angle)], 1)
    spin = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    draws = rotation_chance.symmetry_draws(spin, 100, 0)
    np.testing.assert_allclose(draws @ np.array([0.0, 0.0, 1.0]), np.tile([0, 0, 1.0], (100, 1)),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(
        rotation_chance.ceiling(points, spin, 4000, 0), 100 * (1 - 4 * r / np.pi / 0.1), atol=1.0
    )
    flip = {"symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).ravel().tolist()]}
    np.testing.assert_allclose(
        rotation_chance.ceiling(points, flip, 4000, 0), 50 + 50 * (1 - 2 * r / 0.1), atol=1.5
    )
    assert rotation_chance.ceiling(points, {"diameter": 60.0}, 100, 0) == 100.0


def test_generator_frame_benchmark_writes_frames(tmp_path):
    """bench_synthetic times whole frames through the generator's private job type: a change of
    its fields must not break the benchmark silently."""
    import bench_synthetic

    clock = bench_synthetic._time_frames((24, 32), 1, tmp_path)
    assert clock.wall > 0 and clock.cpu > 0
    assert len(list((tmp_path / "train" / "000000" / "rgb").glob("*.png"))) == 2


def test_rotation_probe_crops_every_object_and_reports_each_class(tmp_path):
    """The probe crops every ground-truth object visible enough (its box centre at the crop's
    centre), trains for the given steps and reports every class's validation rotation error at the
    five marks of the schedule."""
    import rotation_probe

    from transpose_jax.data import synthetic

    root = synthetic.generate(
        tmp_path / "ds", num_images=10, seed=2, image_size=(48, 64), objects_per_image=(2, 3),
        split_fractions=(0.6, 0.4, 0.0), progress=False,
    )  # fmt: skip
    images, labels, rotations, ds = rotation_probe.crops(root, "train", 16, 0.3)
    infos = [
        info
        for path in sorted((root / "train").glob("*/scene_gt_info.json"))
        for entries in json.loads(path.read_text()).values()
        for info in entries
    ]
    assert len(labels) == sum(i["visib_fract"] >= 0.3 for i in infos) > 6
    assert images.shape == (len(labels), 16, 16, 3) and rotations.shape == (len(labels), 3, 3)
    gram = rotations @ rotations.transpose(0, 2, 1)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-5)
    rec = ds[0]
    x0, y0, x1, y1 = rec["boxes"][0]
    centre = rec["image"][round((y0 + y1) / 2), round((x0 + x1) / 2)].astype(int)
    assert np.abs(images[0, 8, 8].astype(int) - centre).max() < 60  # same surface, resampled
    result = rotation_probe.probe(root, size=16, steps=8, batch=8, loss="matrix")
    assert [row["step"] for row in result["rows"]] == [0, 2, 4, 6, 8]
    assert result["classes"] == ["apple", "avocado", "banana", "lemon", "orange"]
    for row in result["rows"]:
        present = [e for e in row["val_rot_deg"] if not np.isnan(e)]
        assert present and all(0.0 <= e <= 180.0 for e in present)
    assert all(np.isfinite(row["train_loss"]) for row in result["rows"][1:])
    assert "| 8 |" in rotation_probe.table(result)
    with pytest.raises(ValueError, match="loss"):
        rotation_probe.probe(root, loss="cosine")

    def refuse(token):
        raise AssertionError(f"{token} in the JSON")

    # --json: a class without validation crops (NaN in the table) is null, strict JSON
    out = tmp_path / "probe.json"
    argv = ["--root", str(root), "--size", "16", "--steps", "2", "--batch", "8", "--json", str(out)]
    assert rotation_probe.main(argv) == 0
    saved = json.loads(out.read_text(), parse_constant=refuse)
    assert saved["classes"] == result["classes"] and [r["step"] for r in saved["rows"]] == [0, 1, 2]
    assert saved["rows"][0]["train_loss"] is None  # no training step before step 0


def test_rotation_chance_shows_a_class_without_detections_as_a_dash(tmp_path, capsys):
    """bin/evaluate writes null for the mean rotation error of a class none of whose objects
    was detected; rotation_chance --results crashed formatting it."""
    import rotation_chance

    from transpose_jax.data import synthetic

    root = synthetic.generate(
        tmp_path / "ds", num_images=4, seed=2, image_size=(48, 64), objects_per_image=(1, 2),
        split_fractions=(0.5, 0.0, 0.5), progress=False,
    )  # fmt: skip
    missed = dict(add_auc=0.0, add_s_auc=0.0, mean_rot_deg=None)
    seen = dict(add_auc=51.25, add_s_auc=90.5, mean_rot_deg=33.0)
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"refined": {"classes": {"apple": missed, "banana": seen}}}))
    argv = ["--root", str(root), "--num-poses", "20", "--results", str(results)]
    assert rotation_chance.main(argv) == 0
    rows = {line.split(" | ")[0].strip("| "): line for line in capsys.readouterr().out.splitlines()}
    assert rows["apple"].endswith("| 0.0 | 0.0 | – |") and rows["banana"].endswith(
        "| 51.2 | 90.5 | 33.0 |"
    ), rows


def test_turn_times_the_calls_and_counts_their_page_faults():
    """run._turn: TURN_WARMUP untimed calls, then n timed ones, with the faults per timed call;
    each call here maps 4 MiB afresh and writes every 4 KiB page of it."""
    import mmap

    calls = []

    def one() -> None:
        buf = mmap.mmap(-1, 4 * 2**20)
        for offset in range(0, len(buf), 4096):
            buf[offset] = 1
        buf.close()
        calls.append(1)

    out = run._turn(one, 3)
    assert len(calls) == run.TURN_WARMUP + 3
    assert len(out["times"]) == 3 and min(out["times"]) > 0
    assert out["faults"] >= 1024  # one per page
    assert out["sys_s"] >= 0


def test_numeric_flags_are_refused_before_anything_runs(capsys):
    """run.py's counts, pauses and timeouts: a value that would crash after the compiles (0
    rounds: no median; a negative pause: time.sleep) or silently do nothing (0 threads) is a
    usage error naming the flag."""
    parser = run.build_parser()
    for flag, value in [("--rounds", "0"), ("--steps", "0"), ("--warmup", "-1"),
                        ("--pause", "-0.5"), ("--threads", "0"), ("--step-timeout", "0"),
                        ("--area-timeout", "nan"), ("--rounds", "two")]:  # fmt: skip
        with pytest.raises(SystemExit) as exit_info:
            parser.parse_args([flag, value])
        assert exit_info.value.code == 2
        assert f"argument {flag}:" in capsys.readouterr().err
    args = parser.parse_args(["--rounds", "1", "--warmup", "0", "--pause", "0"])
    assert (args.rounds, args.warmup, args.pause) == (1, 0, 0.0)
    assert common.int_list("1, 2,4") == (1, 2, 4)
    for text in ("", "2,x", "0", "1,-2"):
        with pytest.raises(argparse.ArgumentTypeError):
            common.int_list(text)


def test_run_checks_every_selection_before_the_first_area(monkeypatch, capsys):
    """An unknown --shapes, --pipeline-shapes or --areas name, or more --threads than cores,
    stops run.py before any benchmark runs (they used to be checked after the areas' minutes)."""
    started = []
    monkeypatch.setattr(run, "run_areas", lambda *a: started.append("areas"))
    monkeypatch.setattr(run, "_peak", lambda *a: started.append("peak") or 1.0)
    monkeypatch.setattr(run, "compare_train_step", lambda *a: started.append("step"))
    for argv, message in [
        (["--quick", "--areas", "metrics", "--shapes", "nope"], "--shapes: unknown nope"),
        (["--skip-areas", "--pipeline-shapes", "b1_640x480,zz"], "--pipeline-shapes: unknown zz"),
        (["--areas", "metrics,nope"], "--areas: no benchmarks/bench_<area>.py for nope"),
    ]:
        with pytest.raises(SystemExit, match=message):
            run.main(argv)
    with pytest.raises(SystemExit):
        run.main(["--threads", "10000"])
    assert "--threads 10000: only" in capsys.readouterr().err
    assert started == []
    names, pipeline = run.selected_shapes(run.build_parser().parse_args(["--quick"]))
    assert (names, pipeline) == (list(run.QUICK_SHAPES), [])
    names, pipeline = run.selected_shapes(run.build_parser().parse_args(["--smoke"]))
    assert names == pipeline == list(run.SMOKE_SHAPES)


def test_area_scripts_refuse_bad_flags():
    """bench_metrics --repeats 0 crashed with a KeyError after timing nothing; bench_train
    --paper-batches 2,x with a traceback; bench_loader took a negative --step-ms."""
    import bench_loader
    import bench_metrics

    with pytest.raises(ValueError, match="repeats must be >= 1, got 0"):
        bench_metrics.main(True, repeats=0)
    with pytest.raises(ValueError, match="step_ms must be > 0"):
        bench_loader.main(True, step_ms=-3.0)
    for script, flag, value in [("bench_train.py", "--paper-batches", "2,x"),
                                ("bench_metrics.py", "--repeats", "0"),
                                ("bench_loader.py", "--step-ms", "-3")]:  # fmt: skip
        out = subprocess.run(
            [sys.executable, str(BENCHMARKS / script), flag, value],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 2, out.stderr
        assert out.stderr.splitlines()[-1].startswith(f"{script}: error: argument {flag}:")


def test_rotation_probe_names_its_bad_flags(tmp_path, capsys):
    """rotation_probe: --batch 0 crashed in a reshape (ZeroDivisionError) after cropping every
    object; a --root without a dataset ended in a DatasetError traceback."""
    import rotation_probe

    with pytest.raises(ValueError, match="batch: must be >= 1, got 0"):
        rotation_probe.probe(tmp_path, batch=0)  # refused before the dataset is read
    for argv, message in [
        (["--batch", "0"], "--batch: must be >= 1, got 0"),
        (["--min-visib", "1.5"], "--min-visib: must be in [0, 1], got 1.5"),
        (["--size", "1"], "--size: must be >= 2, got 1"),
        ([], f"--root: {tmp_path}/models/models_info.json: file not found"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            rotation_probe.main(["--root", str(tmp_path), *argv])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


@pytest.mark.slow
def test_run_smoke_measures_every_part_and_writes_the_table(tmp_path, capsys):
    """run.py --smoke end to end (~30 s): the peak, JAX train-step, PyTorch (when installed) and
    pipeline workers answer the protocol, and the figures land in the table and the JSON."""
    have_torch = importlib.util.find_spec("torch") is not None
    argv = ["--smoke", "--skip-areas", "--rounds", "1", "--steps", "1", "--warmup", "0",
            "--pause", "0", "--json", str(tmp_path / "f.json"),
            "--out-dir", str(tmp_path)]  # fmt: skip
    assert run.main(argv + ([] if have_torch else ["--skip-torch"])) == 0
    figures = json.loads((tmp_path / "f.json").read_text())
    key = "train_step_smoke_b2_64x96"
    for name in (f"{key}_jax_s", f"{key}_compile_s", f"{key}_gflop", "matmul_peak_gflops",
                 "backbone_forward_smoke_b2_64x96_peak_fraction", "pipeline_smoke_b2_64x96_s",
                 "matching_smoke_b2_64x96_s"):  # fmt: skip
        assert figures[name] > 0, name
    assert (f"{key}_vs_torch_ratio" in figures) == have_torch
    table = (tmp_path / "table.txt").read_text()
    assert "figures (smoke (plumbing only) run;" in table and f"{key}_jax_s" in table
    assert "FAILED" not in capsys.readouterr().out


def test_quick_area_benchmarks_run_and_agree(capsys):
    """The three cheapest areas with --quick (~15 s together), as run.py's area worker calls
    them: each prints its table and returns finite figures; bench_metrics' kd-tree and JAX
    ADD-S agree with bop_toolkit's per-pose cKDTree to well under a micrometre."""
    import bench_loader
    import bench_matching
    import bench_metrics

    figures = bench_metrics.main(True, repeats=1)
    assert figures["kdtree_batch_max_abs_diff_m"] < 1e-6
    assert figures["jax_vmap_max_abs_diff_m"] < 1e-6
    assert figures["auto_ms_per_1000"] > 0
    assert "ckdtree_per_pose" in capsys.readouterr().out
    figures = bench_matching.main(True)
    for backend in ("scipy", "jax"):
        assert figures[f"{backend}_step"] > 0 and figures[f"{backend}_cost_and_match_step"] > 0
    assert "jit, optax hungarian_algorithm (vmap)" in capsys.readouterr().out
    figures = bench_loader.main(True, step_ms=30.0)
    assert figures["synthetic_120x160_loader_images_per_s"] > 0
    assert 0.0 <= figures["synthetic_120x160_wait_fraction"]
    assert all(np.isfinite(v) for v in figures.values())
    assert "synthetic_120x160_decode_ms" in capsys.readouterr().out


def test_restore_benchmark_reads_what_inference_uses(capsys):
    """bench_restore --quick on configs/tiny.py: a partial restore returns the parameters (or
    their average) and the batch statistics only, a third of the state without the average and
    a quarter with it (Adam's moments, and the other copy, unread)."""
    import bench_restore

    figures = bench_restore.main(True, rounds=1)
    assert 0.3 < figures["tiny_read_fraction"] < 0.36
    assert 0.23 < figures["tiny_ema_read_fraction"] < 0.27
    assert figures["tiny_inference_mib"] == figures["tiny_ema_inference_mib"]
    assert all(np.isfinite(v) and v > 0 for v in figures.values())
    assert "read fraction" in capsys.readouterr().out


def test_peak_fractions_divide_by_a_peak_of_the_run_dtype(monkeypatch):
    """The backbone's fraction divided a bfloat16 forward by a float32 peak while the train
    step's took a bfloat16 one: both peaks now take one rule (bfloat16 off the CPU only)."""
    import argparse

    import jax

    args = argparse.Namespace(dtype="bfloat16")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert run.peak_dtype(args) == "bfloat16"
    assert run.peak_dtype(argparse.Namespace(dtype="float32")) == "float32"
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert run.peak_dtype(args) == "float32"
