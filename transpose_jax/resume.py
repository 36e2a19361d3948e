"""What a rerun of ``bin/train`` into an existing run folder may change before it resumes.

A resume restores the networks' weights, the optimizer and the data position from the newest
checkpoint and goes on under the rerun's config. Some changes would make the weights mean
something else and are refused (:func:`check_config_changes`: a trained network's ``model.*`` or
``depth.*`` keys; :func:`check_resumed_classes`: the detector's classes); the others resume with
a warning that names them, and a checkpoint whose shapes do not fit is explained by the keys in
which the config differs from the run's own (:func:`mismatch_hint`).
"""

from __future__ import annotations

import json
import logging
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections
import numpy as np

from transpose_jax import config as config_lib
from transpose_jax import optim
from transpose_jax.data.io import DatasetError
from transpose_jax.run_files import load_model_info

log = logging.getLogger(__name__)


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


#: Config keys that may change between a run and its resumption without a warning.
RESUME_FREE = ("train.steps", "train.log_every", "train.eval_every", "train.eval_batches",
               "train.checkpoint_every", "train.keep_checkpoints", "train.plot_every",
               "train.tensorboard", "train.accumulate", "data.prefetch", "eval.")  # fmt: skip


#: The config sections that define each network: a resumed run that changes one of their
#: keys (but :data:`~transpose_jax.pretrained.COMPUTE_ONLY_SETTINGS`) would read its saved
#: weights with another meaning (a rotation frame, a depth range), so the resume is refused.
NETWORK_SECTIONS = {"detector": "model", "depth": "depth"}


def _differences(saved: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The flattened keys outside :data:`RESUME_FREE` whose values differ between two configs
    (``_flat`` dicts), sorted."""
    return sorted(
        k
        for k in set(saved) | set(new)
        if saved.get(k) != new.get(k) and not any(k.startswith(f) for f in RESUME_FREE)
    )


def _listed(keys: Sequence[str], saved: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    """``key (old -> new)`` for the first ten keys, and how many more there are."""
    shown = ", ".join(f"{k} ({saved.get(k)!r} -> {new.get(k)!r})" for k in keys[:10])
    return shown + (f" and {len(keys) - 10} more" if len(keys) > 10 else "")


def check_config_changes(
    saved: Mapping[str, Any],
    config: ml_collections.ConfigDict,
    step: int,
    networks: Sequence[str],
    where: pathlib.Path,
) -> None:
    """Refuse a resume that changes how a trained network reads its weights, and warn about the
    other changed keys outside :data:`RESUME_FREE` and about a new ``train.steps``: the schedule
    is rebuilt for it, so the run goes on at another learning rate than the saved schedule's (a
    finished cosine restarts warm).

    Raises:
      ConfigError: a key of a trained network's section (``model.*``, ``depth.*``; its dtype
        and dropout aside) that the checkpoint's config holds differs, naming each.
    """
    from transpose_jax.pretrained import COMPUTE_ONLY_SETTINGS

    old, new = _flat(saved), _flat(json.loads(config.to_json_best_effort()))
    # a key newer than the checkpoint's config: the run trained with its default then
    defaults = _flat(json.loads(config_lib.default_config().to_json_best_effort()))
    sections = tuple(f"{NETWORK_SECTIONS[n]}." for n in networks if n in NETWORK_SECTIONS)
    defining = [
        k
        for k in _differences(old, new)
        if k.startswith(sections)
        and k in new
        and (new[k] != defaults.get(k) if k not in old else True)
        and k.split(".", 1)[1] not in COMPUTE_ONLY_SETTINGS
    ]  # a key older than this version (in old only): no setting to restore
    if defining:
        raise config_lib.ConfigError(
            f"cannot resume {where} at step {step}: its networks were trained with other "
            f"settings ({_listed(defining, old, new)}); restore them, or train into a new "
            "--workdir"
        )
    saved_steps = old.get("train.steps")
    if saved_steps is not None and saved_steps != new["train.steps"]:
        opt = config.optimizer.to_dict()
        opt_then = {**opt, **saved.get("optimizer", {})}  # the run's own optimizer settings

        def lr(settings: Mapping[str, Any], total: Any, at: float) -> float:
            return float(optim.learning_rate_schedule(settings, int(total))(int(at)))

        # a schedule that does not depend on its length (a constant rate) is not rebuilt
        ahead = np.linspace(step, max(step, min(int(saved_steps), int(new["train.steps"]))), 5)
        rebuilt = any(lr(opt, saved_steps, at) != lr(opt, new["train.steps"], at) for at in ahead)
        then = lr(opt_then, saved_steps, min(step, saved_steps))
        now = lr(opt, new["train.steps"], step)
        if rebuilt:
            log.warning(
                "resuming at step %d with config.train.steps=%d (the checkpoint's run: %d): the "
                "learning-rate schedule is rebuilt for %d steps, lr %.3g from here where the saved "
                "schedule had %.3g; the run follows neither schedule throughout",
                step, new["train.steps"], saved_steps, new["train.steps"], now, then,
            )  # fmt: skip
    changed = _differences(old, new)
    if changed:
        log.warning(
            "resuming with a config that differs from the checkpoint's in: %s",
            _listed(changed, old, new),
        )


def mismatch_hint(workdir: pathlib.Path, config: ml_collections.ConfigDict) -> str:
    """For a checkpoint that does not fit this config's networks or optimizer: the keys in which
    this config differs from the run's own ``config.json`` (empty when it cannot be read). A key
    newer than the run (absent from its ``config.json``) is named where this config sets it off
    the package default, which the run had in effect."""
    try:
        saved = json.loads((workdir / "config.json").read_text())
    except (OSError, ValueError):
        return ""
    old, new = _flat(saved), _flat(json.loads(config.to_json_best_effort()))
    default = _flat(json.loads(config_lib.default_config().to_json_best_effort()))
    changed = [
        k
        for k in _differences(old, new)
        if k in old or (k in new and k in default and new[k] != default[k])
    ]
    return f"; this config differs from {workdir / 'config.json'} in: {_listed(changed, old, new)}"


def check_resumed_classes(workdir: pathlib.Path, class_names: Sequence[str]) -> None:
    """Refuse to resume a detector on classes other than those it trained on (``models.json``,
    which the resume would rewrite): each class output would go on learning another class."""
    try:
        trained = list(load_model_info(workdir)["names"])
    except (FileNotFoundError, DatasetError):  # none (an old run) or damaged: rewritten next
        return
    if trained != list(class_names):
        raise config_lib.ConfigError(
            f"cannot resume {workdir}: its detector trained on the classes {trained} "
            f"({workdir / 'models.json'}), the training split now gives {list(class_names)}; "
            "each class output would go on learning another class: restore data.obj_ids / "
            "data.class_names (or the dataset; for names alone changed, a classes.json added, "
            f"data.class_names={trained} gives the old ones back), or train into a new --workdir"
        )
