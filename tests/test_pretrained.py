"""Starting networks from converted weights or from other runs (``pretrained.load_pretrained``).

Each refusal names ``config.train.init_<network>`` and what to change; what loads lands in the
right tensors and nowhere else. The task is configs/tiny.py's, as in test_train.
"""

from __future__ import annotations

import logging

import jax
import numpy as np
import pytest
from tiny_runs import OVERRIDES, REPO, BoxesDataset, stage_run

from transpose_jax import train as train_lib
from transpose_jax.checkpoint import Checkpointer, CheckpointMismatch
from transpose_jax.config import ConfigError, load_config
from transpose_jax.pretrained import load_pretrained


@pytest.fixture(scope="module")
def tiny():
    config = load_config(REPO / "configs" / "tiny.py", OVERRIDES)
    return config, train_lib.build_task(config)


def test_run_folders_that_cannot_serve_as_init_are_named(tiny, tmp_path, caplog):
    """A mistyped folder; a run without a checkpoint, without that network, with other network
    settings or other classes; a converted backbone for a zero-step run (its heads would stay
    random)."""
    from transpose_jax import convert

    config, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    error = ConfigError

    def refused(path, match, network="detector", **kw):
        with pytest.raises(error, match=match):
            load_pretrained(state, {network: str(path)}, task, mesh, **kw)

    with pytest.raises(FileNotFoundError, match=r"init_detector=.*long_dett': no such folder"):
        load_pretrained(state, {"detector": str(tmp_path / "long_dett")}, task, mesh)
    (tmp_path / "c" / "checkpoints").mkdir(parents=True)  # bin/train creates it at once
    (tmp_path / "c" / "config.json").write_text(config.to_json_best_effort())
    refused(tmp_path / "c", r"init_depth=.*c': that run has no checkpoint yet", "depth")
    depth_only = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.stage=depth"))
    (tmp_path / "d" / "checkpoints").mkdir(parents=True)
    (tmp_path / "d" / "config.json").write_text(depth_only.to_json_best_effort())
    ck = Checkpointer(tmp_path / "d" / "checkpoints", keep=1, async_save=False)
    ck.save(1, {"x": np.zeros(1)}, {})
    ck.close()
    refused(
        tmp_path / "d",
        r"d': that run trained no detector network \(its config.train.stage='depth'\)",
    )
    other = load_config(REPO / "configs" / "tiny.py",
                        (*OVERRIDES, "model.rotation_frame=allocentric"))  # fmt: skip
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "config.json").write_text(other.to_json_best_effort())
    (tmp_path / "d" / "checkpoints").rename(tmp_path / "e" / "checkpoints")
    refused(
        tmp_path / "e", r"config.model.rotation_frame='allocentric' where this config has 'camera'"
    )
    names = ["c0", "c1", "c2", "c3", "c4"]
    fruit, _ = stage_run(tmp_path / "f", "detector", 0.0, names=names)
    refused(fruit, r"trained on the classes \['c0', .*this config's data has \['class0'",
            class_names=BoxesDataset().models["names"])  # fmt: skip
    bigger = load_config(
        REPO / "configs" / "tiny.py",
        (*OVERRIDES, "train.stage=detector", "data.image_size=(64, 96)"),
    )
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "config.json").write_text(bigger.to_json_best_effort())
    (fruit / "checkpoints").rename(tmp_path / "g" / "checkpoints")
    with caplog.at_level(logging.WARNING, logger="transpose_jax.pretrained"):
        load_pretrained(state, {"detector": str(tmp_path / "g")}, task, mesh)
    assert "that run trained at data.image_size=(64, 96), this config has (64, 64)" in caplog.text
    params, stats = jax.device_get((state.params, state.batch_stats))
    backbone = {"params": params["depth"]["backbone"], "batch_stats": stats["depth"]["backbone"]}
    convert.save_variables(tmp_path / "r18", backbone, {"model": "ResNet", "kwargs": {}})
    refused(tmp_path / "r18", r"init_depth=.*r18' fills \d+ of the depth network's \d+ tensors, "
            r"and config.train.steps=0 trains none", "depth", complete=True)  # fmt: skip
    load_pretrained(state, {"depth": str(tmp_path / "r18")}, task, mesh)  # to train


def test_load_pretrained_backbone_and_errors(tiny, tmp_path):
    """A converted ResNet (bin/convert-weights output) fills the detector's backbone only."""
    from transpose_jax import convert

    _, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    params, stats = jax.device_get((state.params, state.batch_stats))
    backbone = {
        "params": jax.tree.map(lambda x: x + 1.0, params["detector"]["backbone"]),
        "batch_stats": jax.tree.map(lambda x: x * 2.0, stats["detector"]["backbone"]),
    }
    convert.save_variables(tmp_path / "r18", backbone, {"model": "ResNet", "kwargs": {}})
    loaded = load_pretrained(state, {"detector": str(tmp_path / "r18"), "depth": ""},
                                       task, mesh)  # fmt: skip
    new_params, new_stats = jax.device_get((loaded.params, loaded.batch_stats))
    for a, b in zip(jax.tree.leaves(new_params["detector"]["backbone"]),
                    jax.tree.leaves(backbone["params"]), strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(new_stats["detector"]["backbone"]),
                    jax.tree.leaves(backbone["batch_stats"]), strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    for net in ("depth", "detector"):
        rest = {k: v for k, v in new_params[net].items() if net == "depth" or k != "backbone"}
        want = {k: v for k, v in params[net].items() if net == "depth" or k != "backbone"}
        for a, b in zip(jax.tree.leaves(rest), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(a, b)

    backbone["params"]["conv1"]["kernel"] = np.zeros((3, 3, 3, 8), np.float32)
    convert.save_variables(tmp_path / "bad", backbone, {"model": "ResNet", "kwargs": {}})
    with pytest.raises(ValueError, match=r"params/backbone/conv1/kernel is \(3, 3, 3, 8\)"):
        load_pretrained(state, {"detector": str(tmp_path / "bad")}, task, mesh)
    # DETR-DC5 weights (same shapes) into an undilated detector, or the reverse: named, refused;
    # an ImageNet ResNet fills a backbone with or without DC5.
    dilated = not task.modules["detector"].dilation
    convert.save_variables(tmp_path / "dc5", backbone,
                           {"model": "TransPose", "kwargs": {"dilation": dilated}})  # fmt: skip
    with pytest.raises(ValueError, match=f"dilation={dilated}, but config.model.dilation="):
        load_pretrained(state, {"detector": str(tmp_path / "dc5")}, task, mesh)
    good, _ = convert.load_variables(tmp_path / "r18")
    convert.save_variables(tmp_path / "r18_dc5", good,
                           {"model": "ResNet", "kwargs": {"dilation": dilated}})  # fmt: skip
    load_pretrained(state, {"detector": str(tmp_path / "r18_dc5")}, task, mesh)
    # a folder of neither kind ('converted weights ... not found', naming no option), or a run's
    # checkpoints/ folder given for the run: named as such, the run folder suggested
    (tmp_path / "empty").mkdir()
    neither = r"init_detector=.*empty': neither a training run's --workdir .* nor a bin/convert"
    with pytest.raises(ConfigError, match=neither):
        load_pretrained(state, {"detector": str(tmp_path / "empty")}, task, mesh)
    (tmp_path / "run" / "checkpoints" / "5").mkdir(parents=True)
    (tmp_path / "run" / "config.json").write_text("{}")
    inside = rf"; {tmp_path / 'run'} is the run folder it lies in$"
    with pytest.raises(ConfigError, match=inside):
        load_pretrained(state, {"detector": str(tmp_path / "run" / "checkpoints")}, task, mesh)


def test_detr_weights_into_encoder_queries_name_the_setting(tmp_path):
    """DETR's ``query_embed`` has no counterpart with encoder query selection: the error says so."""
    from transpose_jax import convert

    options = ["train.stage=detector", "model.query_selection=encoder", "model.dilation=True"]
    config = load_config(REPO / "configs" / "tiny.py", [*OVERRIDES, *options])
    task = train_lib.build_task(config)
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    detr = {"params": {"query_embed": {"embedding": np.zeros((6, 32), np.float32)}}}
    convert.save_variables(tmp_path / "detr", detr, {"model": "TransPose", "kwargs": {}})
    with pytest.raises(ValueError, match=r"need --config\.model\.query_selection=learned"):
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)


def test_converted_detr_of_another_class_count_names_the_flag(tiny, tmp_path):
    """DETR converted for another class count: the tensor, both shapes, the bin/convert-weights
    flag and the config key; a truncated converted file is named too."""
    from transpose_jax import convert

    config, task = tiny
    error = ConfigError
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    head = jax.device_get(state.params)["detector"]["class_embed"]
    d = head["kernel"].shape[0]
    detr = {"params": {"class_embed": {"kernel": np.zeros((d, 4), np.float32),
                                       "bias": np.zeros(4, np.float32)}}}  # fmt: skip
    meta = {"model": "TransPose", "kwargs": {"num_classes": 3}}
    convert.save_variables(tmp_path / "detr", detr, meta)
    with pytest.raises(error, match=r"init_detector=.*detr': params/class_embed/\w+ is") as info:
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)
    assert "bin/convert-weights --num-classes 5" in str(info.value)
    assert f"config.model.num_classes={config.model.num_classes}" in str(info.value)

    (tmp_path / "detr" / convert.VARIABLES_FILE).write_bytes(b"\x93\x01")  # truncated
    with pytest.raises(error, match=r"init_detector=.*detr': .*variables\.msgpack: not a"):
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)


def test_heads_converted_weights_reinitialised_are_not_loaded(tiny, tmp_path, caplog):
    """The heads a converted DETR's model.json lists as "reinitialised" (rotation_embed,
    translation_embed: random) do not count as loaded: a zero-step run (complete=True) is refused
    naming them, and a training run's log says how many there were."""
    from flax import traverse_util

    from transpose_jax import convert

    _, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    params, stats = jax.device_get((state.params, state.batch_stats))
    detr = {"params": params["detector"], "batch_stats": stats["detector"]}
    heads = ("rotation_embed", "translation_embed")
    fresh = sorted(
        "/".join(k) for k in traverse_util.flatten_dict(detr) if k[1] in heads
    )  # as convert_state_dict lists them: "params/rotation_embed/layers_0/kernel", ...
    assert fresh
    meta = {"model": "TransPose", "kwargs": {}, "reinitialised": fresh}
    convert.save_variables(tmp_path / "detr", detr, meta)
    total = len(jax.tree.leaves(detr))
    with pytest.raises(ConfigError, match=(
        rf"init_detector=.*detr' fills {total - len(fresh)} of the detector network's {total} "
        rf"tensors \({len(fresh)} more, of rotation_embed, translation_embed, were re-initialised "
        r"by bin/convert-weights: model.json 'reinitialised'\), and config.train.steps=0 trains"
    )):  # fmt: skip
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh, complete=True)
    with caplog.at_level(logging.INFO, logger="transpose_jax.pretrained"):
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)
    assert f"detector: {total - len(fresh)} of {total} tensors loaded" in caplog.text
    assert f"({len(fresh)} more, of rotation_embed, translation_embed, were re-init" in caplog.text
    convert.save_variables(tmp_path / "whole", detr, {"model": "TransPose", "kwargs": {}})
    load_pretrained(state, {"detector": str(tmp_path / "whole")}, task, mesh, complete=True)


def test_weights_filling_a_module_in_part_are_refused(tiny, tmp_path):
    """Weights holding some tensors of a module must hold all of it: a shallower ResNet (a
    ResNet-50 into a ResNet-101 backbone has the same names and shapes for its blocks) or a
    DETR with fewer decoder layers loaded before with a log line only, the rest left random."""
    import copy

    from transpose_jax import convert

    _, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    params, stats = jax.device_get((state.params, state.batch_stats))
    shallow = {"params": copy.deepcopy(params["detector"]["backbone"]),
               "batch_stats": copy.deepcopy(stats["detector"]["backbone"])}  # fmt: skip
    for collection in shallow.values():
        del collection["layer4_1"]
    convert.save_variables(tmp_path / "shallow", shallow, {"model": "ResNet", "kwargs": {}})
    with pytest.raises(ConfigError, match=(
        r"init_detector=.*shallow': those weights fill the detector network's backbone only in "
        r"part: params/backbone/layer4_1/conv1/kernel, .* and \d+ more would stay at this "
        r"config's initialisation \(this config's backbone is config.model.backbone_depth=18"
    )):  # fmt: skip
        load_pretrained(state, {"detector": str(tmp_path / "shallow")}, task, mesh)
    detr = {"params": copy.deepcopy(params["detector"]), "batch_stats": stats["detector"]}
    del detr["params"]["transformer"]["decoder"]["layers_1"]
    # the translation head is re-initialised: its setting is no part of the hint
    fresh = [f"params/translation_embed/layers_{i}/{leaf}" for i in range(3)
             for leaf in ("bias", "kernel")]  # fmt: skip
    kwargs = {"num_decoder_layers": 1, "translation": "centre_depth"}
    meta = {"model": "TransPose", "kwargs": kwargs, "reinitialised": fresh}
    convert.save_variables(tmp_path / "detr", detr, meta)
    with pytest.raises(ConfigError, match=(
        r"fill the detector network's transformer only in part: "
        r"params/transformer/decoder/layers_1/.*converted checkpoint has num_decoder_layers=1, "
        r"config.model.num_decoder_layers=2: set --config.model.num_decoder_layers=1"
    )) as info:  # fmt: skip
        load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)
    assert "translation" not in str(info.value), info.value


def test_reinitialised_heads_keep_this_networks_initialisation(tiny, tmp_path):
    """Heads model.json lists as "reinitialised" are random either way: the network keeps its own
    init, so a head of another shape (``model.rotation_input='roi'`` widens ``rotation_embed``;
    no bin/convert-weights flag converts for it) loads instead of being refused, and a head of
    the same shape is not overwritten (another ``--translation`` has another bias prior)."""
    from flax import traverse_util

    from transpose_jax import convert

    _, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    params, stats = jax.device_get((state.params, state.batch_stats))
    detr = {"params": jax.tree.map(lambda x: x + 1.0, params["detector"]),
            "batch_stats": stats["detector"]}  # fmt: skip
    kernel = detr["params"]["rotation_embed"]["layers_0"]["kernel"]
    detr["params"]["rotation_embed"]["layers_0"]["kernel"] = np.concatenate([kernel, kernel])
    fresh = sorted("/".join(k) for k in traverse_util.flatten_dict(detr)
                   if k[1] in ("rotation_embed", "translation_embed"))  # fmt: skip
    meta = {"model": "TransPose", "kwargs": {"rotation": "quaternion"}, "reinitialised": fresh}
    convert.save_variables(tmp_path / "detr", detr, meta)
    loaded = load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)
    new = jax.device_get(loaded.params)["detector"]
    for head in ("rotation_embed", "translation_embed"):
        for a, b in zip(jax.tree.leaves(new[head]), jax.tree.leaves(params["detector"][head]),
                        strict=True):  # fmt: skip
            np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(new["transformer"]),
                    jax.tree.leaves(detr["params"]["transformer"]), strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)


def test_a_run_that_kept_an_average_is_scored_and_continued_from_it(tmp_path, caplog, monkeypatch):
    """optimizer.ema_decay > 0: bin/evaluate (run_files.restore_networks) and another run's
    init_detector read the average, not the step's parameters (eval.use_ema=False: those); the
    new run's own average starts from the weights it loaded, not from its initialisation.
    Neither reads Adam's moments from the checkpoint."""
    import orbax.checkpoint as ocp
    from tiny_runs import saved_run

    from transpose_jax import optim, run_files
    from transpose_jax.checkpoint import Checkpointer

    reads = []
    read_arrays = Checkpointer._read_arrays

    def spy(self, step, item):
        reads.append(read_arrays(self, step, item))
        return reads[-1]

    monkeypatch.setattr(Checkpointer, "_read_arrays", spy)

    def arrays_read(state):  # how many parameters, opt_state arrays and of those the average's
        def read(tree):
            return sum(x is not ocp.PLACEHOLDER for x in jax.tree.leaves(tree))

        ema = optim.inference_params(state.opt_state, None)
        return read(state.params), read(state.opt_state), read(ema)

    settings = (*OVERRIDES, "train.stage=detector", "optimizer.ema_decay=0.9")
    config = load_config(REPO / "configs" / "tiny.py", settings)
    task, mesh = train_lib.build_task(config), train_lib.make_mesh()
    state = jax.device_get(train_lib.init_state(task, mesh))
    average = jax.tree.map(lambda x: x + 0.25, state.params)
    state = state.replace(opt_state=optim.restart_params_ema(state.opt_state, average),
                          step=np.int32(30))  # fmt: skip
    run = saved_run(tmp_path / "run", config, state)

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in
                   zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))  # fmt: skip

    networks, restored = run_files.restore_networks(config, run)
    assert restored == (30, "average") and same(networks["detector"]["params"], average["detector"])
    n_average = len(jax.tree.leaves(average))
    assert arrays_read(reads[-1]) == (0, n_average, n_average)  # the average and no more
    raw = load_config(REPO / "configs" / "tiny.py", (*settings, "eval.use_ema=False"))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.run_files"):
        got, restored = run_files.restore_networks(raw, run)
    assert restored == (30, "own") and same(got["detector"]["params"], state.params["detector"])
    assert arrays_read(reads[-1]) == (n_average, 0, 0)
    assert "the step's own parameters, not their average" in caplog.text
    # the average is optimiser state: a config without it (a resume that turns it off) is refused
    plain = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.stage=detector"))
    refused = r"opt_state/.*params_ema.*saved, not in this config's optimiser state"
    with pytest.raises(CheckpointMismatch, match=refused):
        run_files.restore_networks(plain, run)
    fresh = train_lib.init_state(task, mesh)
    loaded = jax.device_get(load_pretrained(fresh, {"detector": str(run)}, task, mesh))
    assert same(loaded.params, average)
    assert same(optim.inference_params(loaded.opt_state, None), average)


def test_converted_folders_that_would_load_wrong_are_refused(tiny, tmp_path):
    """NaN in a converted file, a folder of no tensor (the network left random, an INFO line
    saying so), the .pth or the msgpack named instead of the folder ('no such folder'), and a
    converted DETR named for the depth network were loaded or refused misleadingly."""
    from flax import serialization

    from transpose_jax import convert

    _, task = tiny
    mesh = train_lib.make_mesh()
    state = train_lib.init_state(task, mesh)
    params = jax.device_get(state.params)["detector"]
    good = {"params": {"transformer": jax.tree.map(np.asarray, params["transformer"])}}
    convert.save_variables(tmp_path / "detr", good, {"model": "TransPose", "kwargs": {}})
    damaged = jax.tree.map(np.copy, good)
    next(iter(jax.tree.leaves(damaged)))[...] = np.nan
    convert.save_variables(tmp_path / "nan", damaged, {"model": "TransPose", "kwargs": {}})
    convert.save_variables(tmp_path / "empty", {"params": {}}, {"model": "TransPose", "kwargs": {}})
    (tmp_path / "detr.pth").write_bytes(serialization.msgpack_serialize({}))
    for paths, message in [
        ({"detector": tmp_path / "nan"}, r"NaN or inf in 1 converted tensor\(s\), first params/"),
        ({"detector": tmp_path / "empty"}, r"the converted weights hold no tensor"),
        ({"detector": tmp_path / "detr.pth"}, r"a file; .*convert it first: bin/convert-weights"),
        ({"detector": tmp_path / "detr" / convert.VARIABLES_FILE},
         rf"a file; .*give its folder, {tmp_path / 'detr'}"),
        ({"depth": tmp_path / "detr"}, r"a converted DETR \(TransPose\) fits the detector only"),
    ]:  # fmt: skip
        name = next(iter(paths))
        with pytest.raises(ValueError, match=rf"config\.train\.init_{name}=.*{message}"):
            load_pretrained(state, {k: str(v) for k, v in paths.items()}, task, mesh)
    load_pretrained(state, {"detector": str(tmp_path / "detr")}, task, mesh)  # the good one
