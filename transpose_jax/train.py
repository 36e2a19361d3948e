"""Training: the train state, the jitted train step, and the loop behind ``bin/train``.

``bin/train --config FILE --workdir DIR [--config.KEY=VALUE ...]`` trains the networks of
``config.train.stage`` and writes everything under ``DIR``: ``checkpoints/``, ``metrics.jsonl``,
``plots/`` (:mod:`transpose_jax.monitor`), ``config.json``, ``models.json``, ``camera.json`` (the
training images' intrinsics at the network input) and, when both networks train,
``calibration.json``. Running the same command again resumes from the newest
checkpoint, with the data position and the rng, so an interrupted run (Ctrl-C or SIGTERM saves
first) ends with the same parameters as an uninterrupted one. An error inside the loop (an
unreadable image, a full disk) saves the last finished step before it propagates (one process
only: a multi-host run keeps its newest periodic checkpoint, and the failed process exits at
once, so the others stop too); the final step is saved before the refinement's calibration,
and a rerun of a run without ``calibration.json`` only calibrates.

Stages (``config.train.stage``):

- ``detector``: ``TransPose(**config.model)`` with ``losses.detection_loss`` (matching, eq. 1–2,
  and the Hungarian loss, eq. 3–7, of the final and auxiliary decoder layers);
- ``depth``: ``DepthNetwork(**config.depth)`` with ``depth_losses.depth_loss`` (eq. 8);
- ``both``: the two networks in one step on the *sum* of the two losses. Their parameters are
  disjoint, AdamW is per-parameter and clipping is per network (:mod:`transpose_jax.optim`), so
  each network gets the same updates it would get alone on the same batches: one pass over the
  data instead of two, one compile, no alternation schedule to tune. At the end the refinement
  (eq. 10–14: the depth offset of t_z1 and the fusion weight w1 of ``t = w1·t1 + (1 − w1)·t2``,
  or of the depths alone with ``refine.fusion="depth"``) is calibrated on the validation split.

``config.train.init_<network>`` starts a network from converted weights (``bin/convert-weights``)
or from another training run's folder (:mod:`transpose_jax.pretrained`). With ``train.steps=0``
nothing trains: the networks of two runs (a ``detector`` and a ``depth`` stage, trained apart as
in the paper) are assembled into a ``both`` run, saved at step 0 with its refinement calibrated,
which ``bin/evaluate`` and ``bin/predict`` read like any other.

A fresh network without pretrained weights (``config.train.init_<network>``) gets its frozen
batch-norm statistics from one training batch (``config.train.calibrate_bn``). Every
``eval_every`` steps the validation loss, ADD-S / ADD AUC, <0.1d accuracy and depth errors of
``eval_batches`` batches are logged (:mod:`transpose_jax.validation`, which also calibrates the
refinement). A non-finite loss or gradient stops the run naming the step
and the terms, before anything of that step is saved. bfloat16 compute: ``model.dtype`` and
``depth.dtype`` (parameters, losses and the optimiser stay float32).

The step is one ``jax.jit`` with the batch sharded over a ``"data"`` mesh axis of every device
(all hosts' after ``jax.distributed.initialize``) and the state replicated, so the loss and its
normalisation (the number of targets) are global, exactly as on one device. The state is donated.
``config.data.batch_size`` is the global batch: each of P processes loads ``batch_size / P``.
With ``config.train.accumulate = k`` a step runs its batch as k micro-batches in turn (a
``lax.scan``: the activations of one at a time) and makes one update from the mean of their
gradients: the same update as the whole batch at once up to the losses' normalisers (the
number of targets, the class weights), which each micro-batch takes over its own objects, as
gradient accumulation in DETR-style trainers does; exactly the same where the micro-batches
hold equally many objects.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import pathlib
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NoReturn

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from transpose_jax import config as config_lib
from transpose_jax import host_memory, logs, optim, resume, run_folder, train_data
from transpose_jax.atomic import write_atomic
from transpose_jax.checkpoint import Checkpointer, CheckpointMismatch, CheckpointSaveError
from transpose_jax.monitor import Monitor, summary_writer_class
from transpose_jax.pretrained import load_pretrained
from transpose_jax.run_files import (
    CAMERA_FILE,
    save_camera_info,
    save_model_info,
)

log = logging.getLogger(__name__)

STAGES: dict[str, tuple[str, ...]] = {
    "detector": ("detector",),
    "depth": ("depth",),
    "both": ("detector", "depth"),
}
#: Batch keys the device steps read (``id`` and ``boxes_xyxy`` stay on the host).
DEVICE_KEYS = ("image", "mask", "K", "depth", "labels", "boxes", "R", "t", "valid", "obj_map")
#: Batch keys the detection loss reads (the last four for the ``coords`` term, where present).
TARGET_KEYS = ("labels", "boxes", "R", "t", "valid", "obj_map", "depth", "K", "mask")
EXIT_INTERRUPTED = 130


class NonFiniteLossError(RuntimeError):
    """The loss or the gradients of a step went non-finite; training stopped before saving it."""


@flax.struct.dataclass
class TrainState:
    """Everything a step reads and writes; a pytree of arrays (checkpointed as is).

    Attributes:
      params: ``{"detector": ..., "depth": ...}`` (the networks of the stage), float32.
      batch_stats: the frozen batch-norm tensors, same keys; never trained.
      opt_state: the optax state of :func:`optim.make_optimizer` (with
        ``config.optimizer.ema_decay`` > 0 also the parameters' average, which validation and
        the run's readers use: :func:`optim.inference_params`).
      step: int32 scalar, steps taken.
      rng: uint32 ``[2]`` raw key; step ``s`` uses ``fold_in(rng, s)`` for dropout, so a resumed
        run draws what an uninterrupted one would.
    """

    params: Any
    batch_stats: Any
    opt_state: Any
    step: jax.Array
    rng: jax.Array


@dataclasses.dataclass(frozen=True)
class Task:
    """What the steps are built from, derived once from a config (:func:`build_task`).

    ``modules`` maps network name (``detector`` | ``depth``) to its flax module; ``labels`` is the
    optimiser's group of every parameter (``default`` | ``backbone`` | ``frozen``).
    """

    modules: Mapping[str, nn.Module]
    tx: optax.GradientTransformation
    labels: Any
    schedule: optax.Schedule
    matcher: Mapping[str, Any]
    loss: Mapping[str, Any]
    depth_loss: Mapping[str, Any]
    image_size: tuple[int, int]
    seed: int
    refine_window: int
    #: ``(params, batch_stats)`` of the fresh networks as ``jax.ShapeDtypeStruct`` trees, traced
    #: once here: restoring a checkpoint (:func:`abstract_state`) then traces no network again.
    abstract_variables: tuple[Any, Any]
    #: ``config.eval.score_threshold``: validation's detections below it are misses, as in
    #: ``bin/evaluate``.
    score_threshold: float = 0.0
    #: the user's own loss terms by name (``losses.hungarian_loss``'s ``terms``), weighted in
    #: ``config.loss.weights`` like the built-in ones.
    terms: Mapping[str, Callable] = dataclasses.field(default_factory=dict)
    #: ``config.train.accumulate``: micro-batches a step's batch is split into (one update).
    accumulate: int = 1
    #: jitted steps already built for this task, by (kind, mesh): a run and its resumption in one
    #: process, or training then evaluation, compile once.
    compiled: dict[Any, Callable] = dataclasses.field(default_factory=dict, repr=False)


# ----------------------------------------------------------------------------------- building


def stage_networks(stage: str) -> tuple[str, ...]:
    """The networks ``config.train.stage`` trains."""
    if stage not in STAGES:
        raise config_lib.ConfigError(
            f"config.train.stage={stage!r}: expected one of {', '.join(STAGES)}"
        )
    return STAGES[stage]


def build_modules(config: ml_collections.ConfigDict) -> dict[str, nn.Module]:
    """``TransPose(**config.model)`` and/or ``DepthNetwork(**config.depth)`` for the stage."""
    out: dict[str, nn.Module] = {}
    names = stage_networks(config.train.stage)
    if "detector" in names:
        from transpose_jax.models.detector import TransPose

        out["detector"] = TransPose(**config.model.to_dict())
    if "depth" in names:
        from transpose_jax.models.depth import DepthNetwork

        out["depth"] = DepthNetwork(**config.depth.to_dict())
    return out


#: The number each network folds into the run's key (its place among both networks, so that a
#: ``both`` run draws as it always did).
NETWORK_KEYS = {"depth": 0, "detector": 1}


def _network_key(rng: jax.Array, name: str) -> jax.Array:
    """The key network ``name`` draws its initial parameters or its dropout from, out of
    ``rng``: the same whichever other network the stage trains, so the networks of a ``both``
    run start from the parameters and drop out with the masks of their own-stage runs of the
    same seed (the module doc's "the same updates it would get alone"; a key folded with the
    network's index among the stage's put the detector of a ``detector`` run at 0, of a
    ``both`` run at 1)."""
    return jax.random.fold_in(rng, NETWORK_KEYS[name])


def _init_variables(
    modules: Mapping[str, nn.Module], image_size: tuple[int, int], rng: jax.Array
) -> tuple[dict[str, Any], dict[str, Any]]:
    # lazy_init traces the forward pass abstractly and keeps only the initialisers: the jitted
    # init then compiles no convolution at all.
    params, batch_stats = {}, {}
    image = jax.ShapeDtypeStruct((1, *image_size, 3), jnp.float32)
    for name, module in sorted(modules.items()):
        key = _network_key(rng, name)
        if name == "detector":
            K = jax.ShapeDtypeStruct((1, 3, 3), jnp.float32)
            variables = module.lazy_init(key, image, None, train=False, K=K)
        else:
            variables = module.lazy_init(key, image, train=False)
        params[name] = variables["params"]
        batch_stats[name] = variables.get("batch_stats", {})
    return params, batch_stats


def build_task(
    config: ml_collections.ConfigDict,
    modules: Mapping[str, nn.Module] | None = None,
    *,
    terms: Mapping[str, Callable] | None = None,
    for_training: bool = True,
) -> Task:
    """Modules, optimiser and loss settings of ``config``.

    Args:
      config: a full config (``config_lib.load_config``).
      modules: networks to train instead of the config's (same call signatures); for tests and
        custom models.
      terms: your own loss terms, ``fn(outputs, targets, indices, models) -> TermValues`` by name
        (:mod:`transpose_jax.losses`); each needs a weight in ``config.loss.weights``.
      for_training: False for a task that only restores and runs a run's networks
        (``run_files.load_run``): the loss weights' names are then not checked, so a run trained
        with your own terms evaluates without them.
    Raises:
      ConfigError: (``for_training``) a ``config.loss.weights`` name that is neither built in nor
        in ``terms``.
    """
    from transpose_jax import losses

    terms = dict(terms or {})
    known = {*losses.BUILTIN_TERMS, *terms}
    unknown = sorted(set(config.loss.weights) - known)
    if unknown and for_training:
        raise config_lib.ConfigError(
            f"config.loss.weights: no loss term named {', '.join(unknown)} (built in: "
            f"{', '.join(losses.BUILTIN_TERMS)}; your own join through build_task(terms=...))"
        )
    modules = dict(modules) if modules is not None else build_modules(config)
    image_size = tuple(int(s) for s in config.data.image_size)
    seed = int(config.train.seed)
    abstract_variables = jax.eval_shape(
        lambda: _init_variables(modules, image_size, jax.random.key(seed, impl="rbg"))
    )
    tx, labels, schedule = optim.make_optimizer(
        config.optimizer.to_dict(), abstract_variables[0], int(config.train.steps)
    )
    return Task(
        modules=modules,
        tx=tx,
        labels=labels,
        schedule=schedule,
        matcher=config.matcher.to_dict(),
        loss=config.loss.to_dict(),
        depth_loss=config.depth_loss.to_dict(),
        image_size=image_size,
        seed=seed,
        refine_window=int(config.refine.window),
        abstract_variables=abstract_variables,
        score_threshold=float(config.eval.score_threshold),
        terms=terms,
        accumulate=int(config.train.accumulate),
    )


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: every device of every process)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def _fresh_state(task: Task) -> TrainState:
    # Initialisers draw from an "rbg" key: XLA's RngBitGenerator compiles several times faster
    # on CPU than threefry over the hundreds of parameter tensors (deterministic per platform).
    init_key = jax.random.key(task.seed, impl="rbg")
    return _state_of(task, *_init_variables(task.modules, task.image_size, init_key))


def _state_of(task: Task, params: Any, batch_stats: Any) -> TrainState:
    """Step 0 of ``params`` and ``batch_stats``: the optimiser's initial state, the run's key."""
    return TrainState(
        params=params,
        batch_stats=batch_stats,
        opt_state=task.tx.init(params),
        step=jnp.zeros((), jnp.int32),
        rng=jax.random.key_data(jax.random.fold_in(jax.random.key(task.seed), 1)),
    )


def init_state(task: Task, mesh: Mesh) -> TrainState:
    """Fresh parameters (seed ``config.train.seed``), optimiser state, step 0, replicated."""
    if ("init", mesh) not in task.compiled:
        task.compiled["init", mesh] = jax.jit(
            lambda: _fresh_state(task), out_shardings=NamedSharding(mesh, P())
        )
    return task.compiled["init", mesh]()


def abstract_state(task: Task, mesh: Mesh) -> TrainState:
    """Shapes, dtypes and (replicated) shardings of :func:`init_state`, for restoring; of the
    task's traced variables, so only the optimiser's init is traced (the paper's networks took
    3.2 s to trace again on the 2-core CPU)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding),
        jax.eval_shape(lambda v: _state_of(task, *v), task.abstract_variables),
    )


# -------------------------------------------------------------------------------- the steps


def _float32(tree: Any) -> Any:
    return jax.tree.map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def forward_losses(
    task: Task,
    params: Mapping[str, Any],
    batch_stats: Mapping[str, Any],
    batch: Mapping[str, jax.Array],
    models: Mapping[str, jax.Array],
    rng: jax.Array,
    *,
    train: bool,
) -> tuple[jax.Array, dict[str, jax.Array], dict[str, Any]]:
    """Apply the networks and their losses to a batch.

    Returns:
      ``(loss, metrics, outputs)``: ``loss`` = detection total + depth total; ``metrics`` holds
      ``loss``, ``detection`` and the detection terms under their ``losses`` names, ``depth`` and
      ``depth_<term>``; ``outputs`` the networks' float32 outputs by network name.
    """
    total = jnp.zeros((), jnp.float32)
    metrics: dict[str, jax.Array] = {}
    outputs: dict[str, Any] = {}
    for name, module in sorted(task.modules.items()):
        variables = {"params": params[name], "batch_stats": batch_stats[name]}
        rngs = {"dropout": _network_key(rng, name)} if train else None
        if name == "detector":
            from transpose_jax import losses

            out = _float32(
                module.apply(
                    variables, batch["image"], batch["mask"], train=train, K=batch["K"], rngs=rngs
                )
            )
            targets = {k: batch[k] for k in TARGET_KEYS if k in batch}
            det, terms = losses.detection_loss(
                out, targets, models, matcher=task.matcher, loss=task.loss, terms=task.terms
            )
            metrics["detection"] = det
            metrics.update(terms)
            total = total + det
        else:
            from transpose_jax import depth_losses

            out = module.apply(variables, batch["image"], train=train, rngs=rngs)
            out = out.astype(jnp.float32)
            dep, terms = depth_losses.depth_loss(
                out, batch["depth"], module.max_depth, **task.depth_loss
            )
            metrics["depth"] = dep
            metrics.update({f"depth_{k}": v for k, v in terms.items()})
            total = total + dep
        outputs[name] = out
    metrics["loss"] = total
    return total, metrics, outputs


def micro_batches(batch: Mapping[str, jax.Array], k: int) -> dict[str, jax.Array]:
    """``batch``'s ``[B, ...]`` arrays as ``[k, B / k, ...]``: micro-batch i takes the images
    ``i, i + k, i + 2k, …``, so each device's rows of a ``"data"``-sharded batch (contiguous
    blocks of ``B / devices``, a multiple of k) stay on it.

    Raises:
      ValueError: a batch that k does not divide, naming ``config.train.accumulate``.
    """
    sizes = {x.shape[0] for x in batch.values()}
    if any(size % k for size in sizes):
        raise ValueError(
            f"a batch of {sorted(sizes)} images does not split into config.train.accumulate={k} "
            "micro-batches; data.batch_size must be a multiple of it"
        )
    return {
        key: x.reshape(x.shape[0] // k, k, *x.shape[1:]).swapaxes(0, 1) for key, x in batch.items()
    }


def _train_step(task: Task, state: TrainState, batch: Mapping[str, jax.Array], models: Any):
    rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

    def loss_fn(params: Any, batch: Any, rng: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        # Frozen stages: no gradient at all, so XLA drops their backward pass.
        params = jax.tree.map(
            lambda p, lab: jax.lax.stop_gradient(p) if lab == "frozen" else p, params, task.labels
        )
        loss, metrics, _ = forward_losses(
            task, params, state.batch_stats, batch, models, rng, train=True
        )
        return loss, metrics

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if task.accumulate == 1:
        (_, metrics), grads = grad_fn(state.params, batch, rng)
    else:  # one micro-batch's activations at a time; the mean of their gradients and metrics

        def micro(grads: Any, xs: tuple[Any, jax.Array]) -> tuple[Any, dict[str, jax.Array]]:
            (_, metrics), g = grad_fn(state.params, xs[0], jax.random.fold_in(rng, xs[1]))
            return jax.tree.map(jnp.add, grads, g), metrics

        zeros = jax.tree.map(jnp.zeros_like, state.params)
        k = task.accumulate
        grads, stacked = jax.lax.scan(micro, zeros, (micro_batches(batch, k), jnp.arange(k)))
        grads = jax.tree.map(lambda g: g / k, grads)
        # the losses' means; the depth loss's pixel counts (``*_pixels``) add up
        metrics = {
            key: jnp.sum(m, axis=0) if key.endswith("_pixels") else jnp.mean(m, axis=0)
            for key, m in stacked.items()
        }
    updates, opt_state = task.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics["grad_norm"] = optax.tree.norm(grads)
    metrics["lr"] = task.schedule(state.step)
    new = state.replace(params=params, opt_state=opt_state, step=state.step + 1)
    return new, metrics


def make_train_step(
    config: ml_collections.ConfigDict,
    *,
    task: Task | None = None,
    mesh: Mesh | None = None,
) -> Callable[[TrainState, Any, Any], tuple[TrainState, dict[str, jax.Array]]]:
    """The jitted ``step(state, batch, models) -> (state, metrics)``; ``state`` is donated.

    ``batch`` holds :data:`DEVICE_KEYS` sharded on the mesh's ``"data"`` axis (see
    :func:`device_batch`), ``models`` the dataset's ``points``/``symmetric``/``diameter``
    (replicated). ``metrics``: scalars, see :func:`forward_losses`, plus ``grad_norm`` and ``lr``.
    """
    task = task if task is not None else build_task(config)
    mesh = mesh if mesh is not None else make_mesh()
    if ("train", mesh) not in task.compiled:
        repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
        task.compiled["train", mesh] = jax.jit(
            lambda state, batch, models: _train_step(task, state, batch, models),
            in_shardings=(repl, data, repl),
            out_shardings=(repl, repl),
            donate_argnums=(0,),
        )
    return task.compiled["train", mesh]


def device_batch(batch: Mapping[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's numpy batch -> global arrays sharded on ``"data"`` (keys the steps use)."""
    sharding = NamedSharding(mesh, P("data"))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(batch[k]))
        for k in DEVICE_KEYS
        if k in batch
    }


def device_models(models: Mapping[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """The dataset's model arrays, replicated on the mesh."""
    sharding = NamedSharding(mesh, P())
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v), np.shape(v))
        for k, v in models.items()
    }


def calibrate_batch_stats(
    task: Task, state: TrainState, batch: Mapping[str, Any], names: Sequence[str], mesh: Mesh
) -> TrainState:
    """Frozen batch-norm statistics of ``names`` networks from the real pixels of one batch of
    training images (``models/bn_calibration.py``: for training without pretrained weights); they
    stay frozen. ``batch`` is the whole batch on every process, sharded over the mesh's
    ``"data"`` axis as the training step's (each device runs its rows; the statistics reduce
    across devices), so its size must divide by the device count."""
    from transpose_jax.models.bn_calibration import calibrate_batch_norm

    repl, rows = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    arrays = {  # the global batch on every process: each device looks its rows up
        k: jax.make_array_from_process_local_data(rows, np.asarray(batch[k]), np.shape(batch[k]))
        for k in ("image", "mask", "K")
    }
    # Statistics over the real cells only where the batch has padding; an unpadded batch keeps
    # the plain means (the same arithmetic as before masks were taken into account).
    padded = not np.asarray(batch["mask"]).all()
    batch_stats = dict(state.batch_stats)
    for name in names:
        module = task.modules[name]
        if ("bn", name, mesh, padded) not in task.compiled:

            def run(variables, image, mask, K, module=module, name=name):
                def apply(v):
                    if name == "detector":
                        return module.apply(v, image, mask, train=False, K=K)
                    return module.apply(v, image, train=False)

                return calibrate_batch_norm(apply, variables, mask if padded else None)

            task.compiled["bn", name, mesh, padded] = jax.jit(run, out_shardings=repl)
        variables = {"params": state.params[name], "batch_stats": state.batch_stats[name]}
        batch_stats[name] = task.compiled["bn", name, mesh, padded](variables, **arrays)
    return state.replace(batch_stats=batch_stats)


# --------------------------------------------------------------------------------- the loop


class _Interrupt:
    """Ctrl-C (SIGINT) or SIGTERM (what Slurm and Kubernetes send before a kill) sets a flag the
    loop checks after each step (:meth:`agreed`); a second one aborts. So does SIGHUP (the
    terminal or ssh session of a run in its foreground closing, which would kill it unsaved),
    unless it is ignored (``nohup``: the run goes on). ``mesh``: the training mesh, over which
    the processes of a multi-host run compare their flags; ``start``: the step the loop resumes
    after."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, mesh: Mesh, start: int) -> None:
        self.requested = False
        self._done = start  # the last step the loop has checked the flag after
        self._previous: dict[int, Any] = {}
        self._mesh = mesh
        self._vote: jax.Array | None = None  # the last step's flags, reduced, in flight
        self._reduce: Callable[[jax.Array], jax.Array] | None = None

    def __enter__(self) -> _Interrupt:
        if threading.current_thread() is threading.main_thread():
            hangup = getattr(signal, "SIGHUP", None)  # not on Windows
            extra = (hangup,) if hangup and signal.getsignal(hangup) != signal.SIG_IGN else ()
            self._previous = {s: signal.signal(s, self._handle) for s in (*self.SIGNALS, *extra)}
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("%s during step %d: saving a checkpoint and stopping (again to abort)",
                    signal.Signals(signum).name, self._done + 1)  # fmt: skip

    def agreed(self, step: int) -> bool:
        """Whether to stop after ``step``: a process was asked to, by the step before.

        A signal reaches the processes of a multi-host run at different steps, and one that
        stopped alone would wait in the checkpoint's collective save while the others wait in
        the next step's. So each step every process sends its flag into a max over the mesh
        (one integer a device, dispatched like a step and read one step later, when the step
        before it has finished anyway: no stall), and all stop after the same step, one or two
        steps after the signal."""
        self._done = step
        if jax.process_count() == 1:
            return self.requested
        if self._reduce is None:
            self._reduce = jax.jit(jnp.max, out_shardings=NamedSharding(self._mesh, P()))
        flags = np.full(len(self._mesh.local_devices), self.requested, np.int32)
        local = jax.make_array_from_process_local_data(NamedSharding(self._mesh, P("data")), flags)
        previous, self._vote = self._vote, self._reduce(local)
        return previous is not None and bool(np.asarray(previous.addressable_data(0)))

    def __exit__(self, *exc: object) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)


def _host_copy(state: TrainState) -> TrainState:
    """A numpy copy of the state, so a save in flight never reads a donated buffer."""
    return jax.tree.map(lambda x: np.array(x, copy=True), state)


@dataclasses.dataclass
class _Pending:
    """The metrics of a dispatched step, read on the host one step later (no stall)."""

    step: int
    metrics: dict[str, jax.Array]
    wait_s: float
    ids: list[str]


def _intervals(config: ml_collections.ConfigDict) -> dict[str, int]:
    """The ``log_every``, ``eval_every``, ``checkpoint_every`` and ``plot_every`` intervals of
    ``config.train`` (steps), each ≥ 1 (``eval_every`` ≥ 0: 0 is no validation)."""
    every = {k: int(config.train[k]) for k in ("log_every", "eval_every", "checkpoint_every",
                                               "plot_every")}  # fmt: skip
    for key, value in every.items():
        if value < (0 if key == "eval_every" else 1):
            raise config_lib.ConfigError(
                f"config.train.{key}={value}: must be ≥ {0 if key == 'eval_every' else 1}"
                + (" (0 = no validation)" if key == "eval_every" else " (steps)")
            )
    return every


def _check_inits(
    config: ml_collections.ConfigDict, networks: tuple[str, ...], workdir: pathlib.Path
) -> None:
    """Refuse ``config.train.init_<network>`` for a network the stage does not train, or naming
    the run's own folder, and ``train.steps=0`` (assembling) without every network's init."""
    steps = int(config.train.steps)
    for name in ("detector", "depth"):
        if name not in networks and config.train[f"init_{name}"]:
            raise config_lib.ConfigError(
                f"config.train.init_{name}={config.train[f'init_{name}']!r}: "
                f"config.train.stage={config.train.stage!r} trains no {name} network"
            )
    if steps == 0:
        missing = [n for n in networks if not config.train[f"init_{n}"]]
        if missing:
            raise config_lib.ConfigError(
                "config.train.steps=0 trains nothing: it assembles the networks of "
                "config.train.init_* (and calibrates the refinement), but "
                + ", ".join(f"config.train.init_{n}" for n in missing)
                + " is empty"
            )
    for name in networks:
        source = str(config.train[f"init_{name}"])
        if source and pathlib.Path(source).resolve() == workdir.resolve():
            raise config_lib.ConfigError(
                f"config.train.init_{name}={source!r} is this run's own --workdir: a run "
                "starts from another run's folder (resuming a run needs no init_*)"
            )


def _warn_frozen_at_random(labels: Mapping[str, Any], scratch: Sequence[str]) -> None:
    """Warn about the ``scratch`` networks (no ``config.train.init_<network>``) that
    ``config.optimizer.frozen_patterns`` freezes in part: those parameters keep their random
    initial values for the whole run. DETR's frozen stem and ``layer1`` (the default) are meant
    for ImageNet weights; ``--config.optimizer.frozen_patterns='()'`` trains them."""
    for name in scratch:
        leaves = jax.tree_util.tree_flatten_with_path(labels[name])[0]
        frozen = [optim.param_path(path) for path, label in leaves if label == "frozen"]
        if frozen:
            log.warning(
                "config.optimizer.frozen_patterns freezes %d parameter tensors of the %s network "
                "(%s/%s, ...), which starts from random weights (config.train.init_%s is empty): "
                "they keep their random values for the whole run. Give the network pretrained "
                "weights (config.train.init_%s), or train them with "
                "--config.optimizer.frozen_patterns='()'",
                len(frozen), name, name, frozen[0], name, name,
            )  # fmt: skip


def _start_or_resume(
    config: ml_collections.ConfigDict,
    task: Task,
    mesh: Mesh,
    ckpt: Checkpointer,
    loader: Any,
    train_ds: Any,
    state: TrainState | None,
    inits: Mapping[str, str],
    class_names: Sequence[str] | None,
) -> tuple[int, TrainState]:
    """``(start step, state)``: a fresh run's state (``state``, already loaded from ``inits``,
    or loaded now) with the frozen batch norm of its scratch networks calibrated, or the newest
    intact checkpoint of ``ckpt`` with the loader's position. A resume that reads other data
    or reassembles other networks (``train.steps=0``) is refused."""
    from transpose_jax.data import pipeline

    steps, networks = int(config.train.steps), tuple(sorted(task.modules))
    data_cfg, global_batch = config.data.to_dict(), int(config.data.batch_size)
    start = ckpt.latest_step()
    if start is None:
        if state is None:  # the steps seen before the run folder was made are gone
            state = load_pretrained(init_state(task, mesh), inits, task, mesh,
                                    class_names=class_names, complete=steps == 0)  # fmt: skip
        scratch = [n for n in networks if not config.train[f"init_{n}"]]
        _warn_frozen_at_random(task.labels, scratch)
        if config.train.calibrate_bn and scratch:  # one micro-batch: train.accumulate's memory
            micro = global_batch // int(config.train.accumulate)
            first = pipeline.build_loader(
                train_ds, data_cfg, train=True, prefetch=1, process_index=0, process_count=1,
                batch_size=micro,
            )  # fmt: skip
            with first:
                state = calibrate_batch_stats(task, state, next(iter(first)), scratch, mesh)
            k = int(config.train.accumulate)
            log.info("frozen batch norm of %s calibrated on %d training images (one %s)",
                     ", ".join(scratch), micro,
                     "batch" if k == 1 else f"micro-batch of train.accumulate={k}")  # fmt: skip
        start = 0
        log.info("fresh run: %s, %d steps, batch %d on %d device(s)",
                 "+".join(networks), steps, global_batch, mesh.size)  # fmt: skip
    else:
        # a damaged newest step: the newest one that reads, with a warning naming it
        try:
            start, state, meta = ckpt.restore_newest_intact(abstract_state(task, mesh))
        except CheckpointMismatch as e:  # name the flag, not only the tensors
            raise CheckpointMismatch(
                f"{e}{resume.mismatch_hint(ckpt.directory.parent, config)}"
            ) from None
        inside = int(jax.device_get(state.step))
        if inside != start or meta.get("step", start) != start or "data" not in meta:
            what = ("no loader position (meta 'data')" if "data" not in meta
                    else f"step {inside} inside")  # fmt: skip
            raise config_lib.ConfigError(
                f"cannot resume {ckpt.directory / str(start)}: the folder of step {start} holds "
                f"{what}: a step folder copied or renamed from another run or step; move it "
                "out of checkpoints/ (the newest intact step before it is then resumed)"
            )
        try:
            loader.restore(meta["data"])
        except ValueError as e:
            raise config_lib.ConfigError(
                f"cannot resume {ckpt.directory}: {e}. The run was saved reading other data "
                "(config.data.batch_size, config.data.seed, the training split's images or the "
                "number of processes differ); restore them, or train into a new --workdir"
            ) from None
        saved_train = meta.get("config", {}).get("train", {})
        for name in networks:
            before, now = saved_train.get(f"init_{name}", ""), str(config.train[f"init_{name}"])
            if steps == 0 and before != now:
                held = (f"a run trained to step {start}" if start > 0 else "networks assembled "
                        f"from config.train.init_{name}={before!r}")  # fmt: skip
                raise config_lib.ConfigError(
                    f"{ckpt.directory} already holds {held}, not networks from "
                    f"config.train.init_{name}={now!r}: assemble into a new --workdir"
                )
        resume.check_config_changes(meta.get("config", {}), config, start, networks,
                                    ckpt.directory)  # fmt: skip
        if class_names is not None:
            resume.check_resumed_classes(ckpt.directory.parent, class_names)
        log.info("resumed from %s at step %d of %d", ckpt.directory, start, steps)
    return start, state


def _write_calibration(
    config: ml_collections.ConfigDict,
    eval_step: Callable,
    state: TrainState,
    val_ds: Any,
    models: Mapping[str, jax.Array],
    mesh: Mesh,
    path: pathlib.Path | None,
) -> None:
    """Calibrate the refinement (eq. 10–14, ``validation.calibrate_refinement``) on every object
    of the validation split and write it, with the ``step`` of ``state``, to ``path`` (None: not
    this process's to write)."""
    from transpose_jax import validation  # it builds on this module's task and state

    calibration = validation.calibrate_refinement(
        eval_step, state, validation.val_batches(config, val_ds, None, pad=True), models,
        mesh, num_classes=int(config.model.num_classes),
        per_class=bool(config.refine.per_class), w1=float(config.refine.w1),
        fusion=str(config.refine.fusion),
    )  # fmt: skip
    # the step it was fitted at: run_files warns when it serves the networks of another one;
    # the window its offsets were measured with: run_files refuses another
    calibration["step"] = int(jax.device_get(state.step))
    calibration["window"] = int(config.refine.window)
    if path is not None:
        # atomic: a kill mid-write leaves no truncated file that a rerun would take for a
        # finished calibration
        write_atomic(path, json.dumps(calibration, indent=1) + "\n")
    log.info("refinement calibrated on the validation split (%d detected objects): w1 %s, depth "
             "offset %s m", calibration["objects"], np.round(calibration["w1"], 3).tolist(),
             np.round(calibration["depth_offset"], 4).tolist())  # fmt: skip


def train(
    config: ml_collections.ConfigDict,
    workdir: str | pathlib.Path,
    *,
    task: Task | None = None,
    datasets: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Train (or resume) the run in ``workdir``; see the module docstring.

    Args:
      config: the locked config.
      workdir: the run folder (created).
      task: ``build_task(config)`` (the default), or one built with other modules; a task
        reused across calls keeps its compiled steps.
      datasets: ``{"train": ds, "val": ds}`` (sequences of records with ``.models``, see
        ``data/``) replacing the config's ``data`` splits; a missing ``val`` is built.
    Returns:
      ``dict(status="done" | "interrupted", step, train=last train row, val=last val row)``.
    Raises:
      NonFiniteLossError: a step's loss or gradients went non-finite (nothing was saved after
        the last good checkpoint).
      ConfigError: an interval ``train.*_every`` < 1 (``eval_every`` < 0), a step schedule that
        would train with its drop inside the warmup, a batch size that does not split over the
        devices, a validation split smaller than one batch, a training or
        validation split without a target object (BOP layout).
    """
    lock: list[Any] = []  # the run folder's lock, held until the run returns or raises
    workdir = pathlib.Path(workdir).expanduser()  # "--workdir=~/x": no shell expands it there
    root = pathlib.Path(str(config.data.root)).expanduser()
    if workdir.absolute() == root.absolute():
        raise config_lib.ConfigError(
            f"--workdir {workdir} is config.data.root: the run's files (camera.json, "
            "checkpoints/) would go among the dataset's; give the run a folder of its own"
        )
    try:
        return _train(config, workdir, task, datasets, lock)
    finally:
        for handle in lock:
            handle.close()  # releases the flock


def _train(
    config: ml_collections.ConfigDict,
    workdir: pathlib.Path,
    task: Task | None,
    datasets: Mapping[str, Any] | None,
    lock: list[Any],
) -> dict[str, Any]:
    from transpose_jax import validation  # it builds on this module's task and state
    from transpose_jax.data import pipeline

    primary = jax.process_index() == 0
    steps = int(config.train.steps)
    every = _intervals(config)
    if (_latest_step(workdir / "checkpoints") or 0) < steps:  # a run that trains
        optim.check_step_decay(config.optimizer, steps)
    mesh = make_mesh()
    if config.train.keep_host_memory and jax.default_backend() == "cpu":
        host_memory.keep_freed_memory()  # no page faults on the step's buffers (~10 % of a step)
    global_batch = int(config.data.batch_size)
    if global_batch % mesh.size or global_batch % jax.process_count():
        raise config_lib.ConfigError(
            f"config.data.batch_size={global_batch} must be a multiple of the {mesh.size} devices "
            f"({jax.process_count()} processes): the batch is split evenly between them"
        )
    accumulate = int(config.train.accumulate)
    if global_batch % (mesh.size * accumulate):
        raise config_lib.ConfigError(
            f"config.data.batch_size={global_batch} must be a multiple of config.train."
            f"accumulate={accumulate} times the {mesh.size} devices: each device splits its "
            "share of the batch into that many micro-batches"
        )
    task = task if task is not None else build_task(config)
    networks = tuple(sorted(task.modules))
    _check_inits(config, networks, workdir)
    data_cfg = config.data.to_dict()
    if primary and config.train.tensorboard:
        summary_writer_class()  # installed, or a ConfigError before the data are rendered
    if primary:  # refused before the data render, nothing made there
        run_folder.check_existing(workdir, lock)
    if datasets is None:
        _check_regenerate(config, workdir)
    datasets = train_data.build_datasets(config, datasets, networks)
    train_ds = datasets["train"]
    refinement = "detector" in networks and "depth" in networks
    inits = {n: str(config.train[f"init_{n}"]) for n in networks}
    class_names = list(train_ds.models["names"]) if "detector" in networks else None
    state = None
    if _latest_step(workdir / "checkpoints") is None:  # fresh: init weights that do not fit
        state = load_pretrained(  # are refused before the run folder is made
            init_state(task, mesh), inits, task, mesh, class_names=class_names,
            complete=steps == 0,
        )  # fmt: skip
    if primary:  # after the checks: a refused config leaves no run folder behind
        run_folder.claim_workdir(workdir, lock)
    models_np = {}
    if "detector" in networks:
        models_np = pipeline.model_arrays(
            train_ds.models, int(data_cfg["num_points"]), int(data_cfg["seed"])
        )
    models = device_models(models_np, mesh)
    loader = pipeline.build_loader(
        train_ds, data_cfg, train=True, batch_size=global_batch // jax.process_count()
    )

    ckpt = Checkpointer(workdir / "checkpoints", keep=int(config.train.keep_checkpoints))
    start, state = _start_or_resume(
        config, task, mesh, ckpt, loader, train_ds, state, inits, class_names
    )
    warmup = int(config.optimizer.warmup_steps)
    if start < steps <= warmup:
        log.warning("config.optimizer.warmup_steps=%d >= config.train.steps=%d: the learning "
                    "rate ramps for the whole run and ends at %.0f %% of config.optimizer.lr",
                    warmup, steps, 100.0 * steps / warmup)  # fmt: skip
    # config.json is what bin/evaluate, bin/predict and init_* read as the config the run
    # trained with: written with the first checkpoint this call saves (a resume that trains
    # nothing, or stops on its first step, leaves the one of the steps on disk)
    config_written = not primary
    if primary and not (workdir / "config.json").is_file():  # fresh (or the file was removed)
        write_atomic(workdir / "config.json", config.to_json_best_effort(indent=2) + "\n")
    if primary:  # after a successful restore: a refused resume leaves the run's own files
        if models_np:
            save_model_info(workdir, {**train_ds.models, **models_np,
                                      "names": train_ds.models["names"]})  # fmt: skip
        cameras, windows = pipeline.sample_cameras(train_ds, data_cfg)
        if len(cameras):
            save_camera_info(workdir, cameras, tuple(data_cfg["image_size"]), windows)
        else:  # the loader will say why; predict and evaluate then check no camera
            (workdir / CAMERA_FILE).unlink(missing_ok=True)  # an earlier start's: not these
            log.warning("no training image read for %s: it is not written", CAMERA_FILE)
    train_step = make_train_step(config, task=task, mesh=mesh)
    eval_step = validation.make_eval_step(config, task=task, mesh=mesh)
    monitor = Monitor(
        workdir,
        total_steps=steps,
        start_step=start,
        batch_size=global_batch,
        tensorboard=bool(config.train.tensorboard),
        enabled=primary,
    )
    last = {"train": {}, "val": {}}
    saved_step = start if ckpt.latest_step() is not None else None  # None: nothing saved yet
    position = loader.state()  # the data position of `state`: saved with it
    pending: _Pending | None = None
    resolved = [start]  # the newest step whose metrics reached the monitor

    def resolve() -> None:
        nonlocal pending
        if pending is None:
            return
        host = {k: float(v) for k, v in jax.device_get(pending.metrics).items()}
        bad = sorted(k for k, v in host.items() if not math.isfinite(v))
        if bad:
            hint = " (every loss term is finite; the gradients are not)" if bad == [
                "grad_norm"] else ""  # fmt: skip
            newest = ckpt.newest_complete()  # on disk, not merely started
            kept = (f"The newest checkpoint, step {newest} in {ckpt.directory}, is kept"
                    if newest is not None else f"No checkpoint was saved yet in "
                    f"{ckpt.directory}")  # fmt: skip
            older = [s for s in ckpt.all_steps() if newest is not None and s < newest]
            if newest is not None and newest == pending.step - 1:  # this step's own weights
                kept += (
                    f" (its weights gave this step's loss: if a resume with a lower lr fails "
                    f"again at once, they had diverged; move {ckpt.directory / str(newest)} "
                    "aside to resume from "
                    + (f"step {older[-1]})" if older else "the start: no older step is kept)")
                )
            raise NonFiniteLossError(
                f"step {pending.step}: non-finite {', '.join(bad)}{hint} (batch {pending.ids}); "
                f"stopped without saving this step. {kept}: lower config.optimizer.lr, raise "
                f"config.optimizer.warmup_steps or check those images"
            )
        monitor.update(pending.step, host, data_wait_s=pending.wait_s)
        resolved[0], pending = pending.step, None

    def resolve_and_log() -> None:
        """Resolve, then write the train row of the steps since the last log step (on a stop
        between log steps; without it those steps would be missing from ``metrics.jsonl``)."""
        resolve()
        if monitor.unwritten_steps:
            last["train"] = monitor.write_train(resolved[0], {})

    def save(step: int, extra: Mapping[str, Any] = ()) -> None:
        nonlocal saved_step, config_written
        meta = {"step": step, "data": position, "config": json.loads(
            config.to_json_best_effort()), **dict(extra)}  # fmt: skip
        ckpt.save(step, _host_copy(state), meta)
        saved_step = step
        if not config_written:  # once the save holding this config is on disk
            ckpt.wait()
            write_atomic(workdir / "config.json", config.to_json_best_effort(indent=2) + "\n")
            config_written = True

    def run_validation(step: int) -> None:
        t0 = time.perf_counter()
        batches = validation.val_batches(config, datasets["val"], int(config.train.eval_batches))
        row = validation.validate(eval_step, state, batches, models, mesh,
                                  int(config.train.accumulate))  # fmt: skip
        if row:
            monitor.write(step, "val", row)
            last["val"] = row
            log.info("step %d validation: %s", step, _summary(row))
        monitor.exclude(time.perf_counter() - t0)

    status = "done"
    try:
        with _Interrupt(mesh, start) as interrupt, _redirect_logging():
            it = iter(loader)
            for step in range(start + 1, steps + 1):
                t0 = time.perf_counter()
                batch = next(it)
                wait = time.perf_counter() - t0
                if step == start + 1 and "depth" in task.modules:  # before any step of it
                    pipeline.check_depth_range(batch["depth"], float(config.depth.max_depth),
                                               "train")  # fmt: skip
                state, metrics = train_step(state, device_batch(batch, mesh), models)
                position = loader.state()  # not before: a failed transfer or dispatch leaves
                resolve()  # `state` at the step before, whose position is the one saved
                pending = _Pending(step, metrics, wait, list(batch.get("id", [])))
                if step % every["log_every"] == 0 or step == steps:
                    resolve()
                    last["train"] = monitor.write_train(step, {})
                    ckpt.check()  # a background save that failed stops the run now
                if every["eval_every"] > 0 and (step % every["eval_every"] == 0 or step == steps):
                    resolve()
                    run_validation(step)
                if step % every["checkpoint_every"] == 0 and step != steps:
                    resolve()
                    save(step)
                if step % every["plot_every"] == 0 or step == steps:
                    t1 = time.perf_counter()
                    monitor.plot()
                    monitor.exclude(time.perf_counter() - t1)
                if step != steps and interrupt.agreed(step):
                    resolve_and_log()
                    if saved_step != step:
                        save(step)
                    ckpt.wait()
                    status = "interrupted"
                    log.warning("interrupted at step %d: checkpoint saved in %s; run the same "
                                "command again to resume", step, ckpt.directory)  # fmt: skip
                    break
            else:
                resolve()
                if start < steps or ckpt.latest_step() is None:  # steps=0: assembled, saved
                    save(steps)
                    ckpt.wait()  # the trained state is on disk before the calibration runs
                else:
                    log.info("already trained to step %d (config.train.steps=%d)", start, steps)
                calibration_file = workdir / "calibration.json"
                calibrate = refinement and (start < steps or not calibration_file.is_file())
                # a signal during the last step or its validation: stop before the calibration,
                # which a rerun then makes alone (an older step's file, stale now, is removed
                # for it); several processes calibrate, not having agreed on the stop
                if calibrate and interrupt.requested and jax.process_count() == 1:
                    calibration_file.unlink(missing_ok=True)
                    status = "interrupted"
                    log.warning("interrupted after the last step, %d: checkpoint saved in %s; run "
                                "the same command again to calibrate the refinement", steps,
                                ckpt.directory)  # fmt: skip
                elif calibrate:
                    _write_calibration(config, eval_step, state, datasets["val"], models, mesh,
                                       calibration_file if primary else None)  # fmt: skip
        ckpt.wait()
        monitor.plot()
        final_step = int(jax.device_get(state.step))
    except Exception as error:
        if not isinstance(error, NonFiniteLossError):  # that loss is global: all stop at once
            _save_after_failure(error, resolve_and_log, save, state, saved_step, ckpt)
            run_folder.note_alone(error)  # the others may be in this step's collectives
        raise
    finally:
        loader.close()
        monitor.close()
        ckpt.close()
    if status == "done" and last["train"]:
        log.info("training done at step %d: %s", final_step, _summary(last["train"]))
    return {"status": status, "step": final_step, **last}


def _check_regenerate(config: ml_collections.ConfigDict, workdir: pathlib.Path) -> None:
    """Refuse ``data.regenerate=True`` with other rendering settings (``pipeline.RENDER_KEYS``)
    than a run in ``workdir`` trained on: the render would replace its data before the resume
    refuses them, and the data the checkpoint trained on would be gone.

    Raises:
      ConfigError: naming the keys, their saved and new values.
    """
    from transpose_jax.data.pipeline import RENDER_KEYS

    data = config.data
    if data.get("dataset") != "synthetic" or not data.get("regenerate"):
        return
    step = _latest_step(workdir / "checkpoints")
    try:
        saved = json.loads((workdir / "config.json").read_text())["data"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # no record of the run's data (resume checks what the checkpoint holds)
    now = json.loads(config.to_json_best_effort())["data"]
    changed = [k for k in RENDER_KEYS if saved.get(k) != now.get(k)]
    if step is not None and changed:
        shown = ", ".join(f"data.{k} ({saved.get(k)!r} -> {now.get(k)!r})" for k in changed)
        raise config_lib.ConfigError(
            f"config.data.regenerate=True would render data.root anew for the run at step "
            f"{step} in {workdir}, which trained on other data ({shown}): its resume would be "
            "refused after the data it trained on were replaced; train into a new --workdir"
        )


def _latest_step(directory: pathlib.Path) -> int | None:
    """The newest complete checkpoint step in ``directory``, read without creating it."""
    if not directory.is_dir():
        return None
    ckpt = Checkpointer(directory, keep=1000, async_save=False, read_only=True)
    try:
        return ckpt.latest_step()
    finally:
        ckpt.close()


def _save_after_failure(
    error: Exception,
    resolve: Callable[[], None],
    save: Callable[[int], None],
    state: TrainState,
    saved_step: int | None,
    ckpt: Checkpointer,
) -> None:
    """On an error inside the loop (a loader or disk failure, a bug in a custom term), save the
    last good state if it is newer than the newest checkpoint, so a rerun resumes from there.
    Nothing is saved if that state's metrics are not finite or its buffers were donated to the
    step that failed; the original error is raised either way.

    A multi-host run saves nothing here: the save is collective, and an error of one process
    (an unreadable image of its shard) leaves the others in the next step's collectives, so the
    save would hang them all; the run resumes from its newest periodic checkpoint instead.
    ``saved_step``: the newest step whose save started, None if none did. A failed save
    (:class:`CheckpointSaveError`) is not tried again: its message names the newest complete
    step."""
    if isinstance(error, CheckpointSaveError):
        return
    if jax.process_count() > 1:  # waiting on the save could block on the others here
        log.error("%s on process %d: no checkpoint saved after it (a save needs every process); "
                  "the newest started is %s", type(error).__name__, jax.process_index(),
                  "none" if saved_step is None else f"step {saved_step}")  # fmt: skip
        return
    on_disk = ckpt.newest_complete()
    newest = "none yet" if on_disk is None else f"step {on_disk}"
    try:
        resolve()  # the last dispatched step's metrics must be finite before it is saved
        done = int(jax.device_get(state.step))
        if done > (saved_step or 0):
            save(done)
            ckpt.wait()
            log.error("%s at step %d: its state saved in %s; the same command resumes from it",
                      type(error).__name__, done, ckpt.directory)  # fmt: skip
    except Exception as e:  # never mask the original error
        log.error("%s: no checkpoint saved after it (%s: %s); the newest is %s",
                  type(error).__name__, type(e).__name__, e, newest)  # fmt: skip


def _summary(row: Mapping[str, float]) -> str:
    keys = ("loss", "detection", "depth", "add_s_auc", "add_auc", "accuracy_01d",
            "depth_abs_rel", "steps_per_s")  # fmt: skip
    return ", ".join(f"{k} {row[k]:.4g}" for k in keys if k in row)


@contextlib.contextmanager
def _redirect_logging() -> Iterator[None]:
    """Log lines above the progress bar instead of through it."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm():  # the root logger's console handler, as setup_logging made
        yield


# ------------------------------------------------------------------------------ command line


def build_parser() -> argparse.ArgumentParser:
    """``bin/train`` flags."""
    parser = argparse.ArgumentParser(
        prog="bin/train",
        description=(
            "Train TransPose (detector, depth network or both, per config.train.stage). "
            "Rerunning the same command resumes from the newest checkpoint in WORKDIR."
        ),
    )
    config_lib.add_arguments(parser)
    group = parser.add_argument_group(
        "multi-host", "run one process per host; all must see the same WORKDIR (shared disk)"
    )
    group.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() (on Slurm, Open MPI, Kubernetes and Cloud TPU "
        "the flags below are detected; else give them or set JAX_COORDINATOR_ADDRESS)",
    )
    group.add_argument("--coordinator-address", help="host:port of process 0")
    group.add_argument("--num-processes", type=int, help="number of processes (hosts)")
    group.add_argument("--process-id", type=int, help="this process's index, 0..N-1")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``bin/train``: returns the exit status (0 done, 1 non-finite loss, 130 interrupted; a
    config, dataset or checkpoint that cannot be used exits with 2 and a one-line message)."""
    parser = build_parser()
    args, config = config_lib.parse_args(parser, argv)
    explicit = (args.coordinator_address, args.num_processes, args.process_id)
    if args.num_processes is not None and args.num_processes < 1:
        parser.error(f"--num-processes {args.num_processes}: must be ≥ 1")
    if args.process_id is not None and not (
        0 <= args.process_id < (args.num_processes if args.num_processes is not None else 2**31)
    ):
        parser.error(
            f"--process-id {args.process_id}: must lie in 0..N-1 for --num-processes N "
            f"({args.num_processes})"
        )
    if args.distributed or any(x is not None for x in explicit):
        try:
            jax.distributed.initialize(
                coordinator_address=args.coordinator_address,
                num_processes=args.num_processes,
                process_id=args.process_id,
            )
        except ValueError as e:  # some of the flags, or no cluster to read the rest from
            named = (
                ("--coordinator-address", args.coordinator_address),
                ("--num-processes", args.num_processes),
                ("--process-id", args.process_id),
            )
            flags = [flag for flag, value in named if value is not None]
            given = ", ".join((["--distributed"] if args.distributed else []) + flags)
            parser.error(f"{given}: jax.distributed.initialize refused them ({e}); give all "
                         "three of --coordinator-address (or JAX_COORDINATOR_ADDRESS), "
                         "--num-processes and --process-id, or run where a cluster (Slurm, ...) "
                         "names them")  # fmt: skip
    logs.setup_logging(args.verbosity)
    try:
        result = train(config, args.workdir)
    except Exception as e:
        if any(run_folder.ALONE in note for note in getattr(e, "__notes__", ())):
            _exit_alone(e, parser.prog)
        if isinstance(e, NonFiniteLossError | CheckpointSaveError):
            log.error("%s", e)
            return 1
        if isinstance(e, config_lib.USER_ERRORS):  # with the loader's note naming the image
            parser.error("; ".join([str(e), *getattr(e, "__notes__", ())]))
        raise
    except KeyboardInterrupt:  # Ctrl-C before the loop (compiling, reading), or a second one
        log.warning("interrupted before a step could be saved: %s/checkpoints holds what was "
                    "saved before; run the same command again to resume", args.workdir)  # fmt: skip
        return EXIT_INTERRUPTED
    return EXIT_INTERRUPTED if result["status"] == "interrupted" else 0


def _exit_alone(error: Exception, prog: str) -> NoReturn:
    """Exit one process of a multi-host run that failed without the others (exit status 2 for a
    dataset or config error, else 1), skipping JAX's at-exit shutdown barrier. There it would
    wait for the others, blocked in the step's collectives, and they for it, until the barrier's
    timeout (``shutdown_timeout_seconds``: 5 minutes, measured on two local processes). Exiting
    closes its connections instead: over gloo the others' collectives fail at once ("Connection
    closed by peer") and they exit the same way; other collectives' failure detection is not
    measured here."""
    if isinstance(error, config_lib.USER_ERRORS):
        print(f"{prog}: error: {error}", *error.__notes__, sep="\n", file=sys.stderr)
        status = 2
    else:
        traceback.print_exception(error)
        status = 1
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
