"""Resuming a run folder (``transpose_jax/resume.py``): the changes a rerun is refused, warned
about, or explained by when its checkpoint does not fit."""

import json
import logging
import re

import numpy as np
import pytest
from tiny_runs import REPO

from transpose_jax import resume
from transpose_jax.config import ConfigError, load_config


def test_a_resume_on_other_classes_is_refused(tmp_path):
    """A resume whose training split gives the classes in another order (a reordered
    data.obj_ids) or others was accepted with at most a generic warning, and models.json
    rewritten: each class output went on learning another class. Refused, naming both lists."""
    from transpose_jax import run_files

    models = dict(names=["apple", "lemon"], diameter=[0.08, 0.07], symmetric=[False, False],
                  points=np.zeros((2, 4, 3)))  # fmt: skip
    resume.check_resumed_classes(tmp_path, ["lemon", "apple"])  # no models.json: not checked
    run_files.save_model_info(tmp_path, models)
    resume.check_resumed_classes(tmp_path, ["apple", "lemon"])
    with pytest.raises(ConfigError,
                       match=r"cannot resume .*: its detector trained on the classes \['apple', "
                       r"'lemon'\] .*now gives \['lemon', 'apple'\]"):  # fmt: skip
        resume.check_resumed_classes(tmp_path, ["lemon", "apple"])


def test_resuming_with_more_steps_warns_that_the_schedule_restarts(caplog):
    config = load_config(REPO / "configs" / "tiny.py", ("train.steps=2000",))  # cosine to 0
    saved = json.loads(load_config(REPO / "configs" / "tiny.py", ("train.steps=1000",)).to_json())
    with caplog.at_level(logging.WARNING, logger="transpose_jax.resume"):
        resume.check_config_changes(saved, config, 1000, ("detector",), REPO)
    (message,) = [r.getMessage() for r in caplog.records if r.name == "transpose_jax.resume"]
    lr = re.search(r"lr (\S+) from here where the saved schedule had (\S+);", message)
    assert "config.train.steps=2000 (the checkpoint's run: 1000)" in message
    assert float(lr[2]) == 0.0 and float(lr[1]) == pytest.approx(config.optimizer.lr / 2, rel=0.01)


def test_the_schedule_warning_gives_the_saved_runs_rate_and_spares_a_constant_one(caplog):
    """The saved schedule's rate was computed with the rerun's optimizer settings (a new lr read
    as the old run's), and a constant rate was said to follow "neither schedule"."""
    tiny_py = REPO / "configs" / "tiny.py"
    saved = json.loads(load_config(tiny_py, ("train.steps=1000",)).to_json())
    faster = load_config(tiny_py, ("train.steps=2000", "optimizer.lr=0.01"))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.resume"):
        resume.check_config_changes(saved, faster, 500, ("detector",), REPO)
    (message,) = [r.getMessage() for r in caplog.records if "schedule is rebuilt" in r.getMessage()]
    then = float(re.search(r"where the saved schedule had (\S+);", message)[1])
    assert then == pytest.approx(saved["optimizer"]["lr"] / 2, rel=0.02)  # half-way down its cosine
    caplog.clear()
    constant = ("optimizer.schedule=constant",)
    saved = json.loads(load_config(tiny_py, ("train.steps=1000", *constant)).to_json())
    longer = load_config(tiny_py, ("train.steps=2000", *constant))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.resume"):
        resume.check_config_changes(saved, longer, 1000, ("detector",), REPO)
    assert not [r for r in caplog.records if "schedule" in r.getMessage()]


def test_resuming_with_other_network_settings_is_refused_naming_them(caplog):
    """The same weights under another ``model.rotation_frame`` or ``depth.max_depth`` mean other
    poses and depths: a resume (and the config.json it would rewrite) is refused for the trained
    networks' keys, dtype aside; other changes and an untrained network's keys only warn."""
    tiny_py = REPO / "configs" / "tiny.py"
    saved = json.loads(load_config(tiny_py).to_json())
    turned = load_config(tiny_py, ("model.rotation_frame=allocentric", "depth.max_depth=3.0"))
    message = (r"cannot resume .*ckpts at step 7: its networks were trained with other settings "
               r"\(depth.max_depth \(2.0 -> 3.0\), model.rotation_frame \('camera' -> "
               r"'allocentric'\)\); restore them")  # fmt: skip
    with pytest.raises(ConfigError, match=message):
        resume.check_config_changes(saved, turned, 7, ("depth", "detector"), REPO / "ckpts")
    with pytest.raises(ConfigError, match=r"\(depth.max_depth \(2.0 -> 3.0\)\)"):
        resume.check_config_changes(saved, turned, 7, ("depth",), REPO / "ckpts")
    free = load_config(tiny_py, ("model.dtype=bfloat16", "optimizer.lr=0.01"))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.resume"):
        resume.check_config_changes(saved, free, 7, ("depth", "detector"), REPO / "ckpts")
    (warning,) = [r.getMessage() for r in caplog.records if r.name == "transpose_jax.resume"]
    assert "model.dtype ('float32' -> 'bfloat16'), optimizer.lr (" in warning, warning
    older = json.loads(load_config(tiny_py).to_json())
    del older["model"]["rotation_frame"]  # a checkpoint older than the key: its default holds
    resume.check_config_changes(older, load_config(tiny_py), 7, ("detector",), REPO)
    older["model"]["gone"] = 3  # a key the code has since dropped: nothing to restore
    resume.check_config_changes(older, load_config(tiny_py), 7, ("detector",), REPO)
    # set off its default, a key newer than the checkpoint changes what the weights were
    # trained under (its default then): refused, not warned
    with pytest.raises(ConfigError, match=r"model.rotation_frame \(None -> 'allocentric'\)"):
        resume.check_config_changes(older, turned, 7, ("detector",), REPO)


def test_a_checkpoint_that_does_not_fit_names_the_config_keys(tmp_path):
    """A resume whose optimizer or network shapes differ from the checkpoint's names the keys in
    which the config differs from the run's config.json, not only the tensors."""
    tiny_py = REPO / "configs" / "tiny.py"
    (tmp_path / "config.json").write_text(load_config(tiny_py).to_json())
    changed = load_config(tiny_py, ("optimizer.clip_norm=0.0",))
    assert resume.mismatch_hint(tmp_path, changed) == (
        f"; this config differs from {tmp_path / 'config.json'} in: optimizer.clip_norm "
        f"({load_config(tiny_py).optimizer.clip_norm!r} -> 0.0)"
    )
    assert resume.mismatch_hint(tmp_path / "none", changed) == ""
    # A run older than a key: named where this config sets it off the default the run had.
    older = json.loads(load_config(tiny_py).to_json())
    del older["model"]["rotation_per_class"], older["model"]["rotation_frame"]
    (tmp_path / "config.json").write_text(json.dumps(older))
    per_class = load_config(tiny_py, ("model.rotation_per_class=True",))
    assert resume.mismatch_hint(tmp_path, per_class) == (
        f"; this config differs from {tmp_path / 'config.json'} in: model.rotation_per_class "
        "(None -> True)"
    )
