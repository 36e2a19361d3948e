"""Every shipped config loads; overrides are typed and checked; errors name the key."""

import argparse
import json
import logging
import pathlib
import re
import textwrap

import pytest

from transpose_jax import config as cfg

CONFIGS = sorted((pathlib.Path(__file__).resolve().parents[1] / "configs").glob("*.py"))
TINY = CONFIGS[0].parent / "tiny.py"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_config_loads_and_is_locked(path):
    c = cfg.load_config(path)
    assert path.read_text().startswith('"""bin/train --config configs/')
    for section in (
        "model",
        "depth",
        "depth_loss",
        "matcher",
        "loss",
        "data",
        "optimizer",
        "train",
    ):
        assert section in c, f"{path.name} lacks section {section}"
    with pytest.raises(AttributeError):
        c.train.not_a_key = 1
    assert len(c.data.image_size) == 2


def test_sections_build_their_modules():
    from transpose_jax.models.depth import DepthNetwork
    from transpose_jax.models.detector import TransPose

    c = cfg.load_config(CONFIGS[0].parent / "tiny.py")
    assert TransPose(**c.model).num_queries == c.model.num_queries
    assert DepthNetwork(**c.depth).backbone_depth == c.depth.backbone_depth


def test_paper_configs_hold_the_paper_settings():
    for name, classes in (("fruit_paper.py", 5), ("ycbv_paper.py", 21)):
        c = cfg.load_config(CONFIGS[0].parent / name)
        m = c.model
        assert (m.backbone_depth, m.num_encoder_layers, m.num_decoder_layers) == (101, 6, 6)
        assert (m.d_model, m.num_heads, m.ffn_dim, m.num_queries) == (256, 8, 2048, 21)
        assert m.num_classes == classes
        assert c.data.image_size == (480, 640) and c.data.batch_size == 16
        assert c.optimizer.lr == 1e-3


def test_overrides_apply_with_types():
    c = cfg.load_config(
        CONFIGS[0].parent / "tiny.py",
        ["--config.train.steps=7", "optimizer.lr=3e-4", "data.image_size=(32, 48)",
         "data.augment=false", "train.stage=depth"],
    )  # fmt: skip
    assert c.train.steps == 7 and isinstance(c.train.steps, int)
    assert c.optimizer.lr == 3e-4
    assert c.data.image_size == (32, 48)
    assert c.data.augment is False
    assert c.train.stage == "depth"


def test_int_override_of_float_is_promoted():
    c = cfg.load_config(CONFIGS[0].parent / "tiny.py", ["optimizer.lr=1"])
    assert isinstance(c.optimizer.lr, float)


def test_mistyped_key_names_the_valid_ones():
    with pytest.raises(cfg.ConfigError) as e:
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["train.stpes=3"])
    msg = str(e.value)
    assert "config.train.stpes" in msg and "steps" in msg and "config.train.steps" in msg


def test_unknown_section_lists_sections():
    with pytest.raises(cfg.ConfigError, match=r"valid sections: .*train"):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["trian.steps=3"])


def test_wrong_type_names_key_and_type():
    with pytest.raises(cfg.ConfigError, match=r"config.train.steps: expected int"):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["train.steps=abc"])
    with pytest.raises(cfg.ConfigError, match=r"config.data.augment: expected a bool"):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["data.augment=maybe"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("refine.window=4", r"config.refine.window=4: must be an odd number"),
        ("data.scenes=48", r"config.data.scenes=48: must be None or a list of scene ids"),
        ("data.image_size=(64,)", r"config.data.image_size=\(64,\): must be \(H, W\)"),
        (
            "data.image_size=(375, 1242)",
            r"config.data.image_size=\(375, 1242\): must be \(H, "
            r"W\): two positive multiples of 4 \(the depth network's stride",
        ),
        ("train.steps=True", r"config.train.steps: expected int, got 'True' \(bool\)"),
        ("train.steps=-1", r"config.train.steps=-1: must be an int ≥ 1, or 0 to assemble"),
        ("train.keep_checkpoints=0", r"config.train.keep_checkpoints=0: must be an int ≥ 1"),
        ("refine.w1=1.5", r"config.refine.w1=1.5: must be a weight in \[0, 1\], or < 0"),
        ("data.rgb_noise=-1", r"config.data.rgb_noise=-1: must be None or a number ≥ 0"),
        ("data.class_names=(1, 2)", r"config.data.class_names=\(1, 2\): must be None, a list"),
        ("data.splits=('train', 'val')", r"config.data.splits=\('train', 'val'\): must be \(train"),
        ("data.max_objects=0", r"config.data.max_objects=0: must be an int ≥ 1"),
        ("data.num_points=0", r"config.data.num_points=0: must be an int ≥ 1"),
        ("data.min_visib_fract=10", r"config.data.min_visib_fract=10.0: must be a fraction in"),
        ("eval.batch_size=0", r"config.eval.batch_size=0: must be an int ≥ 1"),
        ("eval.score_threshold=1.5", r"config.eval.score_threshold=1.5: must be a score in"),
        ("optimizer.lr=-1e-4", r"config.optimizer.lr=-0.0001: must be a learning rate float32"),
        # float32, the step's precision: inf after the compile, or 0 and a run that never moves
        ("optimizer.lr=1e39", r"config.optimizer.lr=1e\+39: must be a learning rate float32 "),
        ("optimizer.lr=1e-50", r"config.optimizer.lr=1e-50: must be a learning rate float32 "),
        # the backbone's rate too (lr * mult): 1e-3 * 1e-30 is 0 in float32, a backbone that
        # never moves though the multiplier is not the 0 that freezes it
        ("optimizer.backbone_lr_mult=1e-30", r"backbone_lr_mult=1e-30: times config.optimizer"),
        ("optimizer.clip_norm=-1", r"config.optimizer.clip_norm=-1.0: must be a gradient norm"),
        ("optimizer.ema_decay=1", r"config.optimizer.ema_decay=1.0: must be a decay in \[0, 1\)"),
        ("train.eval_batches=0", r"config.train.eval_batches=0: must be an int ≥ 1"),
        # one of a fixed set of names, the set read from the module that reads the key
        ("data.dataset=BOP", r"config.data.dataset='BOP': must be one of 'bop', 'ycbv'"),
        ("data.box=amodal", r"config.data.box='amodal': must be one of 'visible', 'full'"),
        ("data.resize_mode=pad", r"config.data.resize_mode='pad': must be one of 'fit', 'crop'"),
        ("data.overflow=drop", r"config.data.overflow='drop': must be one of 'keep_most_visible'"),
        ("data.preset=fruits", r"config.data.preset='fruits': must be one of 'fruit', 'ycbv'"),
        ("data.symmetric=all", r"config.data.symmetric='all': must be one of 'ycbv', 'bop'"),
        ("data.depth_source=lidar", r"config.data.depth_source='lidar': must be one of 'png', "),
        ("optimizer.schedule=linear", r"config.optimizer.schedule='linear': must be one of"),
        # the networks' own settings, checked by the networks
        ("model.roi_level=C0", r"config.model: TransPose.roi_level='C0': choose one of"),
        ("model.num_heads=3", r"config.model: TransPose.d_model=.* divisible by num_heads=3"),
        ("model.backbone_depth=20", r"config.model: .*20"),
        ("depth.min_depth=0.0", r"config.depth: DepthNetwork: need 0 < min_depth < max_depth"),
        ("depth.k_up=4", r"config.depth: DepthNetwork.k_up=4: need a positive odd integer"),
        ("model.dtype=bf16", r"config.model: TransPose.dtype='bf16': choose one of"),
        ("depth_loss.l1=-1.0", r"config.depth_loss.l1=-1.0: need a finite weight >= 0"),
    ],
)
def test_values_the_defaults_cannot_type_are_checked_at_load(override, message, tmp_path):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", [override])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(cfg.load_config(CONFIGS[0].parent / "tiny.py").to_json())
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_run_config(run, [override])
    assert cfg.load_config(CONFIGS[0].parent / "tiny.py", ["data.scenes=[1, 2]"]).data.scenes


def test_none_undoes_a_config_files_value_where_the_key_takes_none(capsys):
    """README: configs/ycbv_paper.py reads the original layout with
    ``--config.data.symmetric_obj_ids=None`` (through bin/train's parse_args). None is taken where
    the key's check or choices accept it or its default is None, refused where its reader would
    fail on it."""
    parser = argparse.ArgumentParser(prog="train")
    cfg.add_arguments(parser)
    paper = str(CONFIGS[0].parent / "ycbv_paper.py")
    argv = ["--config", paper, "--workdir", "w", "--config.data.dataset=ycbv",
            "--config.data.symmetric_obj_ids=None", "--config.data.image_ids=None"]  # fmt: skip
    assert cfg.load_config(paper).data.image_ids == "keyframe.txt"  # the protocol's test frames
    _, c = cfg.parse_args(parser, argv)
    assert c.data.dataset == "ycbv" and c.data.symmetric_obj_ids is None
    assert c.data.image_ids is None
    c = cfg.load_config(
        CONFIGS[0].parent / "tiny.py",
        ["data.class_names=classes.json", "data.class_names=None",  # VALUE_CHECKS takes None
         "data.depth_source=png", "data.depth_source=None",  # CHOICES take None
         "data.depth_root=/k", "data.depth_root=None"],  # default None
    )  # fmt: skip
    assert (c.data.class_names, c.data.depth_source, c.data.depth_root) == (None, None, None)
    for override, message in (
        ("optimizer.frozen_patterns=None", r"config.optimizer.frozen_patterns: expected tuple, "),
        ("data.batch_size=None", r"config.data.batch_size: expected int, got None"),
    ):
        with pytest.raises(cfg.ConfigError, match=message):
            cfg.load_config(CONFIGS[0].parent / "tiny.py", [override])


@pytest.mark.parametrize(
    "override, message",
    [
        ("data.seed=-1", r"config.data.seed=-1: must be an int ≥ 0"),
        ("train.seed=-1", r"config.train.seed=-1: must be an int in \[0, 2\*\*63\)"),
        ("train.seed=9223372036854775808", r"config.train.seed=9223372036854775808: must be"),
        ("optimizer.lr=1e400", r"config.optimizer.lr=inf: must be a learning rate float32 holds"),
        ("optimizer.weight_decay=1e400", r"config.optimizer.weight_decay=inf: must be a number"),
        ("optimizer.clip_norm=1e400", r"config.optimizer.clip_norm=inf: must be a gradient norm"),
        ("optimizer.decay_factor=1e400", r"config.optimizer.decay_factor=inf: must be a number"),
        ("optimizer.backbone_lr_mult=1e400", r"config.optimizer.backbone_lr_mult=inf: must be"),
        ("data.rgb_noise=1e400", r"config.data.rgb_noise=inf: must be None or a number ≥ 0, fin"),
        ("refine.w1=-1e400", r"config.refine.w1=-inf: must be a weight in \[0, 1\], or < 0 \(fin"),
        ("data.augment.brightness=1e400", r"config.data.augment=\{'brightness': inf\}: must be"),
        ("train.log_every=True", r"config.train.log_every: expected int, got 'True' \(bool\)"),
        ("data.max_objects=False", r"config.data.max_objects: expected int, got 'False' \(bool"),
    ],
)
def test_negative_seeds_infinities_and_bools_for_numbers_are_refused(override, message, tmp_path):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", [override])
    (tmp_path / "config.json").write_text(cfg.load_config(CONFIGS[0].parent / "tiny.py").to_json())
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_run_config(tmp_path, [override])


def test_prefetch_check_says_what_zero_does():
    """The loader queues max(prefetch, num_threads, 1) batches: 0 is valid and queues one per
    worker thread, which the check's description says."""
    assert cfg.load_config(CONFIGS[0].parent / "tiny.py", ["data.prefetch=0"]).data.prefetch == 0
    with pytest.raises(cfg.ConfigError, match=(
        r"config.data.prefetch=-1: must be an int ≥ 0 \(the loader queues max\(prefetch, "
        r"num_threads\) batches: up to num_threads, 0 included, one per worker thread\)"
    )):  # fmt: skip
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["data.prefetch=-1"])


def test_augmentation_strengths_override_one_by_one(tmp_path):
    tiny = CONFIGS[0].parent / "tiny.py"
    c = cfg.load_config(tiny, ["data.augment.brightness=0.4", "data.augment.hue=0.05"])
    assert c.data.augment.to_dict() == {"brightness": 0.4, "hue": 0.05}  # the rest: defaults
    (tmp_path / "config.json").write_text(c.to_json())
    assert cfg.load_run_config(tmp_path).data.augment.to_dict() == {"brightness": 0.4, "hue": 0.05}
    with pytest.raises(cfg.ConfigError, match=r"config\.data\.augment is False"):
        cfg.load_config(tiny, ["data.augment=false", "data.augment.brightness=0.4"])
    with pytest.raises(cfg.ConfigError, match=r"config\.data\.augment=.*blur.*strengths ≥ 0"):
        cfg.load_config(tiny, ["data.augment.blur=0.4"])  # not a strength the loader knows
    turned = cfg.load_config(tiny, ["data.augment.rotate=30"])  # degrees, in-plane
    assert turned.data.augment.to_dict() == {"rotate": 30}
    with pytest.raises(
        cfg.ConfigError, match=r"config\.data\.augment=\{'rotate': 200\}: .*at most"
    ):
        cfg.load_config(tiny, ["data.augment.rotate=200"])


def test_missing_file_and_missing_get_config(tmp_path):
    with pytest.raises(cfg.ConfigError, match="config file not found"):
        cfg.load_config(tmp_path / "nope.py")
    bad = tmp_path / "bad.py"
    bad.write_text("X = 1\n")
    with pytest.raises(cfg.ConfigError, match="defines no get_config"):
        cfg.load_config(bad)
    # a run's config.json (or a .py copied without its suffix) was an AssertionError traceback
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(cfg.ConfigError, match=r"config\.json: not a Python config file .*a "
                       r"run's config\.json is read by --workdir alone"):  # fmt: skip
        cfg.load_config(tmp_path / "config.json")
    (tmp_path / "copied").write_text(bad.read_text())
    with pytest.raises(cfg.ConfigError, match=r"copied: not a Python config file"):
        cfg.load_config(tmp_path / "copied")


def test_a_misspelt_key_in_a_config_file_is_refused(tmp_path):
    bad = tmp_path / "typo.py"
    bad.write_text(
        textwrap.dedent("""
        from transpose_jax.config import default_config

        def get_config():
            c = default_config()
            c.data.update(max_objets=10)
            return c
    """)
    )
    with pytest.raises(cfg.ConfigError, match=r"typo\.py: config\.data\.max_objets is not a "
                       r"config key; did you mean config\.data\.max_objects"):  # fmt: skip
        cfg.load_config(bad)
    good = tmp_path / "own_names.py"
    good.write_text(
        textwrap.dedent("""
        from transpose_jax.config import default_config

        def get_config():
            c = default_config()
            c.loss.weights.centre = 2.0
            c.data.split_files = dict(train="lists/train.txt")
            c.data.rgb_noise = 0.0
            return c
    """)
    )
    c = cfg.load_config(good, ["data.split_files.val=lists/val.txt", "loss.weights.extra=0.5"])
    assert c.loss.weights.centre == 2.0 and c.loss.weights.extra == 0.5
    assert dict(c.data.split_files) == {"train": "lists/train.txt", "val": "lists/val.txt"}
    assert c.data.rgb_noise == 0.0
    with pytest.raises(cfg.ConfigError, match=r"unknown config key config\.data\.split_file\.val"):
        cfg.load_config(good, ["data.split_file.val=x"])


def test_parse_args_reports_bad_flags_in_one_line(capsys):
    parser = argparse.ArgumentParser(prog="train")
    cfg.add_arguments(parser)
    tiny = str(CONFIGS[0].parent / "tiny.py")
    args, c = cfg.parse_args(parser, ["--config", tiny, "--workdir", "w", "--config.train.steps=3"])
    assert args.workdir == "w" and c.train.steps == 3
    with pytest.raises(SystemExit) as exit_info:
        cfg.parse_args(parser, ["--config", tiny, "--workdir", "w", "--config.train.nope=3"])
    assert exit_info.value.code == 2  # argparse's usage error, as for any bad flag
    err = capsys.readouterr().err
    assert "Traceback" not in err
    # after argparse's usage lines, the error is one line naming the key
    last = err.strip().splitlines()[-1]
    assert last.startswith("train: error: ") and "config.train.nope" in last, err


def test_run_config_round_trips_with_types(tmp_path):
    c = cfg.load_config(
        CONFIGS[0].parent / "tiny.py", ["data.image_size=(32, 48)", "train.steps=9"]
    )
    (tmp_path / "config.json").write_text(c.to_json_best_effort(indent=2))
    r = cfg.load_run_config(tmp_path, ["eval.batch_size=3"])
    assert r.data.image_size == (32, 48) and isinstance(r.data.image_size, tuple)
    assert r.train.steps == 9 and r.eval.batch_size == 3
    assert r.model.to_dict() == c.model.to_dict()
    parser = argparse.ArgumentParser(prog="evaluate")
    cfg.add_arguments(parser, config_from_run=True)
    _, from_cli = cfg.parse_args(parser, ["--workdir", str(tmp_path)])
    assert from_cli.train.steps == 9


def test_the_coords_term_needs_the_coordinate_head_and_the_object_map():
    """A ``coords`` weight is refused at load unless the RoI head predicts coordinates and the
    batches carry the object map; the message gives the missing flags."""
    long = CONFIGS[0].parent / "fruit_long.py"  # rotation_input="roi" already
    with pytest.raises(cfg.ConfigError, match=(
        r"loss.weights.coords=1.0: the dense coordinate loss needs --config.model.roi_coords=True, "
        r"--config.data.object_map=True"
    )):  # fmt: skip
        cfg.load_config(long, ["loss.weights.coords=1.0"])
    with pytest.raises(cfg.ConfigError, match=r"needs --config.model.rotation_input='roi', --co"):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", ["loss.weights.coords=1.0"])
    c = cfg.load_config(
        long, ["loss.weights.coords=1.0", "model.roi_coords=True", "data.object_map=True"]
    )
    assert c.loss.weights.coords == 1.0 and c.model.roi_coords and c.data.object_map


def test_a_new_loss_weight_joins_a_derived_config_and_its_saved_run(tmp_path):
    # fruit_long.py builds on fruit_synthetic.py, whose load_config has locked the config.
    c = cfg.load_config(
        CONFIGS[0].parent / "fruit_long.py", ["loss.weights.rot_matrix=0.01", "train.steps=9"]
    )
    assert c.loss.weights.rot_matrix == 0.01 and c.loss.weights.pose == 1.0
    (tmp_path / "config.json").write_text(c.to_json_best_effort(indent=2))
    r = cfg.load_run_config(tmp_path)  # bin/evaluate reads the run's own term weights back
    assert r.loss.weights.to_dict() == c.loss.weights.to_dict()
    with pytest.raises(cfg.ConfigError, match=r"config\.train\.nope is not a key of this version"):
        (tmp_path / "config.json").write_text(json.dumps({"train": {"nope": 1}}))
        cfg.load_run_config(tmp_path)


def test_run_config_older_than_textures_poses_and_cues_keeps_its_data(tmp_path):
    """A run saved before data.textures / data.poses / data.cues rendered per-instance looks /
    uniformly random rotations / fruit without marks; re-loading it must not silently switch its
    synthetic data to the new defaults."""
    saved = cfg.load_config(CONFIGS[0].parent / "tiny.py", ["data.cues=natural"]).to_dict()
    data = saved["data"]
    assert (data["textures"], data["poses"], data["cues"]) == ("model", "resting", "natural")
    (tmp_path / "config.json").write_text(json.dumps(saved, default=list))
    loaded = cfg.load_run_config(tmp_path).data
    assert (loaded.textures, loaded.poses, loaded.cues) == ("model", "resting", "natural")
    del saved["data"]["cues"]
    (tmp_path / "config.json").write_text(json.dumps(saved, default=list))
    loaded = cfg.load_run_config(tmp_path).data
    assert (loaded.textures, loaded.poses, loaded.cues) == ("model", "resting", "none")
    assert cfg.load_run_config(tmp_path, ["data.cues=natural"]).data.cues == "natural"
    del saved["data"]["poses"]
    (tmp_path / "config.json").write_text(json.dumps(saved, default=list))
    loaded = cfg.load_run_config(tmp_path).data
    assert (loaded.textures, loaded.poses) == ("model", "uniform")
    del saved["data"]["textures"]
    (tmp_path / "config.json").write_text(json.dumps(saved, default=list))
    assert cfg.load_run_config(tmp_path).data.textures == "instance"
    assert cfg.load_run_config(tmp_path, ["data.textures=model"]).data.textures == "model"
    assert cfg.load_run_config(tmp_path, ["data.poses=resting"]).data.poses == "resting"
    # a BOP run of that age: the synthetic keys keep their defaults (no 'unread' warnings)
    saved["data"]["dataset"] = "bop"
    (tmp_path / "config.json").write_text(json.dumps(saved, default=list))
    loaded = cfg.load_run_config(tmp_path).data
    assert (loaded.textures, loaded.poses) == ("model", "resting")


def test_run_config_errors_name_the_file(tmp_path):
    with pytest.raises(cfg.ConfigError, match=r"config\.json not found"):
        cfg.load_run_config(tmp_path)
    (tmp_path / "config.json").write_text('{"train": {"no_such_key": 1}}')
    with pytest.raises(cfg.ConfigError, match=r"config\.train\.no_such_key"):
        cfg.load_run_config(tmp_path)


# ------------------------------------------ values that used to fail later, deep in a step
@pytest.mark.parametrize(
    "override, message",
    [
        # losses.detection_loss raised inside the first jitted step
        ("matcher.backend=hungarian", r"config.matcher.backend='hungarian': must be one of 'sci"),
        ("matcher.cost_class=1e400", r"config.matcher.cost_class=inf: must be a cost weight ≥ 0"),
        # silently accepted: the matching then prefers the worse boxes
        ("matcher.cost_giou=-1", r"config.matcher.cost_giou=-1.0: must be a cost weight ≥ 0"),
        ("matcher.cost_pose=-5", r"config.matcher.cost_pose=-5.0: must be a cost weight ≥ 0"),
        # silently accepted: a negative eos_coef zeroes the class loss, the others ascend it
        ("loss.eos_coef=-1", r"config.loss.eos_coef=-1.0: must be a number ≥ 0, finite"),
        ("loss.rot_weight=-1", r"config.loss.rot_weight=-1.0: must be a number ≥ 0, finite"),
        ("loss.sigma_giou=-2", r"config.loss.sigma_giou=-2.0: must be a number ≥ 0, finite"),
        # a non-finite loss at the first step
        ("loss.eos_coef=1e400", r"config.loss.eos_coef=inf: must be a number ≥ 0, finite"),
        ("loss.sigma_l1=1e400", r"config.loss.sigma_l1=inf: must be a number ≥ 0, finite"),
        ("loss.weights.pose=1e400", r"config.loss.weights.pose=inf: must be a finite weight ≥ 0"),
        ("loss.weights.pose=-1", r"config.loss.weights.pose=-1.0: must be a finite weight ≥ 0"),
        # a new term's weight has no default to type it: a TypeError inside the jitted step
        ("loss.weights.rot_matrix=abc", r"config.loss.weights.rot_matrix='abc': must be a fin"),
        ("loss.weights.rot_matrix=(1, 2)", r"config.loss.weights.rot_matrix=\(1, 2\): must be"),
        ("loss.weights.rot_matrix=True", r"config.loss.weights.rot_matrix=True: must be a fin"),
        # ValueError in position.sine_position_encoding at the detector's first trace
        ("model.d_model=30", r"config.model.d_model=30: must be a multiple of 4"),
        # ValueError in the ResNet at build_task's first trace
        (
            "data.image_size=(16, 16)",
            r"config.data.image_size=\(16, 16\): H and W must be ≥ 32, the output stride of the "
            r"detector and depth networks' backbone \(config.train.stage='both'\)",
        ),
        # synthetic.ensure: a ValueError naming "image_size", or a ZeroDivisionError
        ("data.render_size=(4, 4)", r"config.data.render_size=\(4, 4\): must be \(H, W\): two i"),
        ("data.num_images=(0, 0, 0)", r"config.data.num_images=\(0, 0, 0\): must be .* train ≥ 1"),
        ("data.num_images=(0, 2, 2)", r"config.data.num_images=\(0, 2, 2\): must be .* train ≥ 1"),
        (
            "data.intrinsics=(80.0, 80.0)",
            r"config.data.intrinsics=\(80.0, 80.0\): must be None "
            r"\(YCB-Video's camera",
        ),
        ("data.objects_per_image=(3, 1)", r"config.data.objects_per_image=\(3, 1\): .*min ≤ max"),
        ("data.objects_per_image=(-1, 2)", r"config.data.objects_per_image=\(-1, 2\): .*0 ≤ min"),
        (
            "data.objects_per_image=(1, 6)",
            r"config.data.objects_per_image=\(1, 6\): at most 5 objects per image, the classes "
            r"of config.data.preset='fruit'",
        ),
        # TypeErrors inside the BOP and KITTI readers, the regex module, pathlib
        ("data.image_ids=5", r"config.data.image_ids=5: must be None, a list of \(scene_id, im_"),
        ("data.split_files.val=5", r"config.data.split_files=\{'val': 5\}: must be split name"),
        ("data.depth_root=5", r"config.data.depth_root=5: must be None or a folder path"),
        ("optimizer.backbone_patterns=(1,)", r"config.optimizer.backbone_patterns=\(1,\): must"),
        ("optimizer.frozen_patterns=(1,)", r"config.optimizer.frozen_patterns=\(1,\): must be"),
        # '' is the current folder: a synthetic dataset would be generated there
        ("data.root=", r"config.data.root='': must be a folder path \(not empty\)"),
    ],
)
def test_values_that_failed_late_are_refused_at_load(override, message, tmp_path):
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_config(TINY, [override])
    (tmp_path / "config.json").write_text(cfg.load_config(TINY).to_json())
    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load_run_config(tmp_path, [override])


def test_every_loss_weight_or_matching_cost_zero_is_refused_where_the_detector_trains():
    zero_loss = ["loss.weights.class=0", "loss.weights.patch=0", "loss.weights.pose=0"]
    zero_cost = ["matcher.cost_class=0", "matcher.cost_bbox=0", "matcher.cost_giou=0"]
    with pytest.raises(cfg.ConfigError, match=r"config.loss.weights=.*: no weight above 0"):
        cfg.load_config(TINY, zero_loss)
    with pytest.raises(cfg.ConfigError, match=r"config.matcher: cost_class, .* are all 0"):
        cfg.load_config(TINY, zero_cost)
    # a depth-only run reads neither section
    c = cfg.load_config(TINY, [*zero_loss, *zero_cost, "train.stage=depth"])
    assert not any(c.loss.weights.values())
    # one cost is enough, as is one term
    assert cfg.load_config(TINY, zero_cost[:2]).matcher.cost_giou == 2.0
    assert cfg.load_config(TINY, zero_loss[:2]).loss.weights.pose == 0.05


def test_values_next_to_the_refused_ones_still_load():
    c = cfg.load_config(
        TINY,
        ["matcher.backend=jax", "matcher.cost_pose=0.5", "loss.eos_coef=0",
         "loss.weights.rot_matrix=0.01", "data.render_size=(8, 8)", "data.num_images=(1, 0, 0)",
         "data.objects_per_image=(0, 5)", "data.image_ids=((1, 0), (1, 3))",
         "data.split_files.val=all", "data.split_files.test=('000001', '000002')",
         "data.depth_root=/kitti/depth", "optimizer.frozen_patterns=()", "model.d_model=36",
         "model.num_heads=2"],
    )  # fmt: skip
    assert c.matcher.backend == "jax" and c.loss.weights.rot_matrix == 0.01
    assert c.data.split_files.to_dict() == {"val": "all", "test": ("000001", "000002")}
    assert cfg.load_config(TINY, ["data.image_ids=test_targets_bop19.json"]).data.image_ids
    # the image only has to cover the stride of the networks the stage runs
    dc5 = ["train.stage=detector", "model.dilation=True"]
    assert cfg.load_config(TINY, [*dc5, "data.image_size=(16, 16)"]).data.image_size == (16, 16)
    with pytest.raises(cfg.ConfigError, match=r"≥ 16, the output stride of the detector netw"):
        cfg.load_config(TINY, [*dc5, "data.image_size=(8, 8)"])
    with pytest.raises(cfg.ConfigError, match=r"≥ 32, the output stride of the depth network's"):
        cfg.load_config(TINY, ["train.stage=depth", "data.image_size=(16, 16)"])
    # queries picked from the encoder's tokens: no more than a 40x40 input's 3x3 at stride 16
    # (refused at load, not in the network's first trace after the data is read)
    enc = [*dc5, "model.query_selection=encoder", "data.image_size=(40, 40)"]
    assert cfg.load_config(TINY, [*enc, "model.num_queries=9"]).model.num_queries == 9
    with pytest.raises(cfg.ConfigError, match=r"config.model.num_queries=10: more than the 9 "
                       r"feature tokens of a 40x40 input at stride 16"):  # fmt: skip
        cfg.load_config(TINY, [*enc, "model.num_queries=10"])
    ycbv = cfg.load_config(TINY, ["data.preset=ycbv", "data.objects_per_image=(1, 21)"])
    assert ycbv.data.objects_per_image == (1, 21)


def test_an_error_inside_a_config_file_names_the_file_and_line(tmp_path, capsys):
    """A value of the wrong type for its key (ml_collections' TypeError), a syntax error or any
    other exception of ``get_config()`` is a ConfigError naming the file and the line, so the
    entry points print it as one line and exit 2 instead of a traceback."""
    typed = tmp_path / "typed.py"
    typed.write_text(
        "from transpose_jax.config import default_config\n\n\ndef get_config():\n"
        "    c = default_config()\n    c.data.batch_size = 8.0\n    return c\n"
    )
    with pytest.raises(cfg.ConfigError, match=rf"{typed}:6: TypeError: .*'batch_size'"):
        cfg.load_config(typed)
    broken = tmp_path / "broken.py"
    broken.write_text("def get_config(:\n")
    with pytest.raises(cfg.ConfigError, match=rf"{broken}:1: SyntaxError: "):
        cfg.load_config(broken)
    parser = argparse.ArgumentParser(prog="train")
    cfg.add_arguments(parser)
    with pytest.raises(SystemExit) as exit_info:
        cfg.parse_args(parser, ["--config", str(typed), "--workdir", str(tmp_path / "w")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"train: error: {typed}:6: TypeError:" in err and "Traceback" not in err


def test_paths_are_accepted_where_a_reader_takes_a_path(tmp_path):
    """pathlib.Path values for the readers' path keys loaded before their checks and must still."""
    c = cfg.load_config(TINY)
    c.unlock()
    c.data.depth_root, c.data.image_ids = tmp_path / "depth", tmp_path / "targets.json"
    c.data.split_files = {"train": tmp_path / "my_train.txt"}
    cfg.check_values(c)
    c.data.root = ""
    with pytest.raises(cfg.ConfigError, match=r"config.data.root='': must be a folder path"):
        cfg.check_values(c)


def test_a_config_file_that_is_not_the_runs_own_is_named_key_by_key(tmp_path, caplog):
    """bin/predict --config FILE used FILE's data.image_size and resize_mode over the run's own
    (a crop run predicted in fit mode at another size) without a word: only a parameter's shape
    is caught by the restore. The overrides given by name are not reported."""
    crop = ["--config.data.image_size=96,96", "--config.data.resize_mode=crop"]
    trained = cfg.load_config(TINY, crop)
    (tmp_path / "config.json").write_text(trained.to_json_best_effort(indent=2))
    given = cfg.load_config(TINY)
    assert cfg.differences_from_run(given, tmp_path) == [
        "data.image_size: (96, 96) -> (64, 64)",
        "data.resize_mode: 'crop' -> 'fit'",
    ]
    asked = ["--config.data.resize_mode=fit"]
    assert cfg.differences_from_run(given, tmp_path, asked) == [
        "data.image_size: (96, 96) -> (64, 64)"
    ]
    assert cfg.differences_from_run(trained, tmp_path) == []
    assert cfg.differences_from_run(given, tmp_path / "elsewhere") == []  # named by the load
    args = argparse.Namespace(config="tiny.py", workdir=str(tmp_path), overrides=[])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.config"):
        cfg.warn_if_run_differs(args, given)
        cfg.warn_if_run_differs(argparse.Namespace(config=None, workdir=str(tmp_path)), given)
    assert caplog.text.count("differs from the run's") == 1
    assert "in 2 keys (saved -> used): data.image_size: (96, 96) -> (64, 64); data.resize_mode" \
        in caplog.text  # fmt: skip


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[1, 2]", "expected an object of config sections, got a list"),
        ('{"model": null}', "config.model is None, expected a section"),
        ('{"data": 5}', "config.data is 5, expected a section"),
    ],
)
def test_a_damaged_run_config_is_a_config_error(tmp_path, text, message):
    """bin/predict and bin/evaluate on a run whose config.json was damaged raised
    AttributeError / TypeError / UnicodeDecodeError tracebacks instead of naming the file."""
    (tmp_path / "config.json").write_text(text)
    with pytest.raises(cfg.ConfigError, match=re.escape(message)):
        cfg.load_run_config(tmp_path)
    (tmp_path / "config.json").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(cfg.ConfigError, match="not valid JSON"):
        cfg.load_run_config(tmp_path)


def test_a_config_file_that_replaces_a_section_is_refused_by_name(tmp_path):
    """``c.model = dict(num_classes=5)`` (instead of ``c.model.update(...)``) ended in a
    KeyError traceback from the value checks; a frozen config in an AttributeError."""
    replaced = tmp_path / "replaced.py"
    replaced.write_text(
        textwrap.dedent("""
        from transpose_jax.config import default_config

        def get_config():
            c = default_config()
            c.model = dict(num_classes=5)
            return c
    """)
    )
    with pytest.raises(cfg.ConfigError, match=r"replaced\.py: config\.model\.\w+ is missing "
                       r"\(\d+ keys in all\): the file replaced a section"):  # fmt: skip
        cfg.load_config(replaced)
    frozen = tmp_path / "frozen.py"
    frozen.write_text(
        textwrap.dedent("""
        import ml_collections
        from transpose_jax.config import default_config

        def get_config():
            return ml_collections.FrozenConfigDict(default_config())
    """)
    )
    assert cfg.load_config(frozen, ["train.steps=3"]).train.steps == 3


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("data.models=2024", "config.data.models=2024: must be None or the path of a BOP models"),
        ("data.distance=(0.9, 0.4)", "config.data.distance=(0.9, 0.4): must be None or (min, max)"),
        ("train.eval_every=-1", "config.train.eval_every=-1: must be an int ≥ 0"),
        ("optimizer.warmup_steps=-1", "config.optimizer.warmup_steps=-1: must be an int ≥ 0"),
    ],
)
def test_values_of_path_distance_and_interval_keys_are_checked(override, message, tmp_path):
    """data.models=2024 was a TypeError traceback where the generator read it; a config
    file's checkpoint_every=True saved every step."""
    with pytest.raises(cfg.ConfigError, match=re.escape(message)):
        cfg.load_config(CONFIGS[0].parent / "tiny.py", [override])
    every = tmp_path / "every.py"
    every.write_text(
        "from transpose_jax.config import default_config\n\n\ndef get_config():\n"
        "    c = default_config()\n    c.train.checkpoint_every = True\n    return c\n"
    )
    with pytest.raises(cfg.ConfigError, match="checkpoint_every=True: must be an int ≥ 1"):
        cfg.load_config(every)
