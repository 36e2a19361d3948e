"""Training throughput of the shipped configs: the real loop of ``train.py`` and the bare step.

    python benchmarks/bench_train.py [--quick] [--paper-batches 1,2,4,8,16]

Each case runs in its own subprocess (separate peak RSS and compile caches):

- ``tiny`` (configs/tiny.py) and ``demo`` (configs/fruit_synthetic.py, what ``make demo``
  trains): ``train.train`` on the config's own synthetic dataset (generated when missing) in a
  temporary workdir, validation off. Figures: ``steps_per_s`` and ``images_per_s`` (median over the
  logged intervals after the first, which holds the compile), ``data_wait_share`` (the loop's time
  blocked on the loader, from ``metrics.jsonl``), ``compile_s`` (first step minus a steady step),
  ``matching_share`` (the jitted matching of every decoder layer — cost matrices and the scipy
  assignment callback — over one train step, both timed here) and ``peak_rss_mb``.
- ``paper_b<N>`` (configs/fruit_paper.py: ResNet-101 detector and depth network, 640×480; not in
  ``--quick``): the bare jitted step on a synthetic batch of N images: ``step_s``,
  ``images_per_s``, ``compile_s``, ``peak_rss_mb`` and ``xla_temp_mb`` (the compiled step's
  temporary buffers, XLA's memory analysis), to show whether batch 16 fits in memory; with
  ``--accumulate K`` (``train.accumulate``: K micro-batches per step) the figures are
  ``paper_b<N>_acc<K>_…``. ``--compile-only`` stops after the compile (``xla_temp_mb`` alone:
  a batch too large to run still shows its memory).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

import common  # noqa: E402

CONFIGS = {
    "tiny": "configs/tiny.py",
    "demo": "configs/fruit_synthetic.py",
    "paper": "configs/fruit_paper.py",
}


def _matching_seconds(config: Any, batch: dict, models: dict, repeats: int = 10) -> float:
    """Median time of the jitted matching of all decoder layers on this config's shapes, and of
    the encoder's token proposals with ``model.query_selection="encoder"``."""
    import math

    import jax
    import jax.numpy as jnp
    import numpy as np

    from transpose_jax import matching
    from transpose_jax.models.resnet import output_stride

    rng = np.random.default_rng(0)
    m = config.model
    layers, b, q = (
        m.num_decoder_layers if config.loss.aux else 1,
        len(batch["image"]),
        m.num_queries,
    )
    c = m.num_classes
    boxes = np.concatenate([rng.uniform(0.2, 0.8, (layers, b, q, 2)),
                            rng.uniform(0.05, 0.3, (layers, b, q, 2))], -1)  # fmt: skip
    outputs = dict(
        logits=jnp.asarray(rng.normal(size=(layers, b, q, c + 1)), jnp.float32),
        boxes=jnp.asarray(boxes, jnp.float32),
        R=jnp.broadcast_to(jnp.eye(3), (layers, b, q, 3, 3)),
        t=jnp.asarray(rng.normal(size=(layers, b, q, 3)), jnp.float32),
    )
    targets = {k: jnp.asarray(batch[k]) for k in ("labels", "boxes", "R", "t", "valid")}
    weights = {k: v for k, v in config.matcher.items() if k != "backend"}
    backend = config.matcher.backend

    proposals = None
    if m.query_selection == "encoder":
        stride = output_stride(m.dilation)
        h, w = batch["image"].shape[1:3]
        tokens = math.ceil(h / stride) * math.ceil(w / stride)
        proposals = dict(
            logits=jnp.asarray(rng.normal(size=(b, tokens, c + 1)), jnp.float32),
            boxes=jnp.asarray(np.broadcast_to(boxes[0, :, :1], (b, tokens, 4)), jnp.float32),
        )

    @jax.jit
    def match(outputs, targets, proposals):
        costs = jax.vmap(lambda o: matching.match_cost(o, targets, weights=weights))(outputs)
        out = [matching.hungarian_match(costs, targets["valid"], backend=backend)]
        if proposals is not None:
            cost = matching.match_cost(proposals, targets, weights=weights)
            out.append(matching.hungarian_match(cost, targets["valid"], backend=backend))
        return out

    return common.time_call(
        lambda: match(outputs, targets, proposals), repeats=repeats, warmup=2
    ).median


def loop_worker(name: str, steps: int, log_every: int) -> dict[str, float]:
    """``train.train`` on the config's dataset; figures from its ``metrics.jsonl``."""
    import jax
    import numpy as np

    from transpose_jax import train
    from transpose_jax.config import load_config
    from transpose_jax.data import pipeline

    overrides = [
        f"train.steps={steps}",
        f"train.log_every={log_every}",
        "train.eval_every=0",
        f"train.checkpoint_every={steps}",
        f"train.plot_every={steps}",
        "optimizer.warmup_steps=0",
    ]  # no warmup: throughput does not depend on the lr
    config = load_config(ROOT / CONFIGS[name], overrides)
    task = train.build_task(config)
    mesh = train.make_mesh()
    data_cfg = config.data.to_dict()
    datasets = {k: pipeline.build_dataset(data_cfg, data_cfg["splits"][i])
                for i, k in ((0, "train"), (1, "val"))}  # fmt: skip
    # Compile by one step on the first batch (the jit cache is the task's, which train() reuses).
    with pipeline.build_loader(datasets["train"], data_cfg, train=True) as loader:
        host = next(iter(loader))
    models = train.device_models(
        pipeline.model_arrays(datasets["train"].models, data_cfg["num_points"], 0), mesh
    )
    batch = train.device_batch(host, mesh)
    step = train.make_train_step(config, task=task, mesh=mesh)
    holder = {"state": train.init_state(task, mesh)}

    def one() -> None:
        holder["state"], metrics = step(holder["state"], batch, models)
        jax.block_until_ready(metrics)

    t0 = time.perf_counter()
    one()
    first = time.perf_counter() - t0
    step_s = common.time_call(one, repeats=5, warmup=1).median
    match_s = _matching_seconds(config, host, models)
    holder.clear()  # free the probe state before the loop
    with tempfile.TemporaryDirectory() as tmp:
        train.train(config, tmp, task=task, datasets=datasets)
        rows = [json.loads(x) for x in (pathlib.Path(tmp) / "metrics.jsonl").read_text().split("\n")
                if x]  # fmt: skip
    rows = [r for r in rows if r["split"] == "train"][1:]  # the first interval holds warm-up
    return dict(
        steps_per_s=statistics.median(r["steps_per_s"] for r in rows),
        images_per_s=statistics.median(r["images_per_s"] for r in rows),
        data_wait_share=float(np.mean([r["data_wait_share"] for r in rows])),
        step_s=step_s,
        compile_s=first - step_s,
        matching_share=match_s / step_s,
        batch=float(config.data.batch_size),
        peak_rss_mb=common.peak_rss_mb(),
    )


def step_worker(name: str, batch_size: int, repeats: int, accumulate: int = 1) -> dict[str, float]:
    """The bare jitted step of a config at ``batch_size`` (``accumulate`` micro-batches) on a
    synthetic batch; ``repeats`` 0: compile only."""
    import jax

    from transpose_jax import train
    from transpose_jax.config import load_config

    overrides = [f"data.batch_size={batch_size}", f"train.accumulate={accumulate}"]
    config = load_config(ROOT / CONFIGS[name], overrides)
    task = train.build_task(config)
    mesh = train.make_mesh(jax.devices()[:1])
    batch, models = common.synthetic_batch(
        batch_size, tuple(config.data.image_size), num_classes=config.model.num_classes,
        max_objects=config.data.max_objects, objects=min(4, config.data.max_objects),
        num_points=config.data.num_points,
    )  # fmt: skip
    dbatch, dmodels = train.device_batch(batch, mesh), train.device_models(models, mesh)
    step = train.make_train_step(config, task=task, mesh=mesh)
    holder = {"state": train.init_state(task, mesh)}
    t0 = time.perf_counter()
    compiled = step.lower(holder["state"], dbatch, dmodels).compile()
    compile_s = time.perf_counter() - t0
    analysis = compiled.memory_analysis()
    temp = {"xla_temp_mb": analysis.temp_size_in_bytes / 2**20} if analysis is not None else {}
    if repeats == 0:
        return dict(compile_s=compile_s, **temp)

    def one() -> None:
        holder["state"], metrics = compiled(holder["state"], dbatch, dmodels)
        jax.block_until_ready(metrics)

    one()
    step_s = common.time_call(one, repeats=repeats, warmup=0).median
    return dict(
        step_s=step_s,
        images_per_s=batch_size / step_s,
        compile_s=compile_s,
        peak_rss_mb=common.peak_rss_mb(),
        **temp,
    )


def _run(args: list[str]) -> dict[str, float]:
    proc = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, cwd=ROOT
    )
    if proc.returncode != 0:
        raise RuntimeError(f"bench_train worker {args} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(
    quick: bool = False,
    paper_batches: tuple[int, ...] = (1, 2, 4, 8, 16),
    accumulate: int = 1,
    compile_only: bool = False,
) -> dict[str, float]:
    common.print_environment()
    results: dict[str, float] = {}
    steps, log_every = (30, 10) if quick else (60, 10)
    if not compile_only:
        for name in ("tiny", "demo"):
            figures = _run(["--worker", "loop", name, str(steps), str(log_every)])
            results.update({f"{name}_{k}": v for k, v in figures.items()})
    if not quick:
        for b in paper_batches:
            repeats = "0" if compile_only else "2"
            figures = _run(["--worker", "step", "paper", str(b), repeats, str(accumulate)])
            tag = f"paper_b{b}" + (f"_acc{accumulate}" if accumulate > 1 else "")
            results.update({f"{tag}_{k}": v for k, v in figures.items()})
    rows = [(k, v) for k, v in results.items()]
    print(common.format_table(rows, ("figure", "value")))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny and demo loops only, 30 steps")
    parser.add_argument("--paper-batches", type=common.int_list, default=(1, 2, 4, 8, 16),
                        help="comma-separated batch sizes of the paper-config step "
                             "(default 1,2,4,8,16; not with --quick)")  # fmt: skip
    parser.add_argument("--accumulate", type=int, default=1,
                        help="train.accumulate of the paper-config step: micro-batches per step "
                             "(default 1)")  # fmt: skip
    parser.add_argument(
        "--compile-only",
        action="store_true",
        help="paper-config steps: compile and report xla_temp_mb only (no loops)",
    )
    parser.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.accumulate < 1:
        parser.error(f"--accumulate {args.accumulate}: must be ≥ 1")
    uneven = [b for b in args.paper_batches if b % args.accumulate]
    if uneven and not args.worker and not args.quick:
        parser.error(f"--paper-batches {uneven}: each must be a multiple of --accumulate "
                     f"{args.accumulate}")  # fmt: skip
    if args.worker:
        kind, name, *rest = args.worker
        if kind == "loop":
            out = loop_worker(name, int(rest[0]), int(rest[1]))
        else:
            out = step_worker(name, int(rest[0]), int(rest[1]), int(rest[2]))
        print(json.dumps(out))
    else:
        main(args.quick, args.paper_batches, args.accumulate, args.compile_only)
