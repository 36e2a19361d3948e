"""The benchmark suite: every ``benchmarks/bench_<area>.py`` plus JAX against the PyTorch reference.

    python benchmarks/run.py [--quick] [--json FILE] [--threads N] [--areas models,depth ...]

Prints the versions, thread settings and XLA flags, then one table of figures:

- each area script's figures (``bench_<area>.main(quick)``, run in its own subprocess so memory,
  peak RSS and compile caches stay separate), prefixed ``<area>_``;
- the matmul peak of this machine, measured in this run (``matmul_peak_gflops``; float32, or
  bfloat16 for ``--dtype bfloat16`` on a GPU, the dtype every peak fraction divides by);
- per training shape (the demo ``demo_b2_320x240`` and the paper ``paper_b2_640x480``,
  ``paper_b16_640x480``; ``--quick``: the demo only): the time of one training step of the
  project's ``train.make_train_step`` (TransPose-R101, 21 classes / queries, detection loss with
  scipy matching, AdamW) and of the same step in ``benchmarks/torch_reference.py``, and their ratio
  ``train_step_<shape>_vs_torch_ratio`` = torch time / JAX time (> 1: JAX is faster); the JAX
  step's compile time, XLA FLOP count, GFLOP/s and fraction of the matmul peak; the ResNet-101
  backbone forward's GFLOP/s on the same images and its fraction of a matmul peak measured
  beside it (five alternating rounds of forward and matmul in the JAX worker, the median of the
  per-round fractions: ``matmul_peak_beside_backbone_<shape>_gflops``); the share of the step
  spent in the Hungarian matching; each worker's peak RSS, minor page faults per step
  (``_faults_per_step``) and share of the step spent in the kernel (``_sys_share``).
  ``train_step_vs_torch_ratio`` (no shape) is the demo shape's.

The JAX and PyTorch steps run in two long-lived worker processes that take turns (JAX, torch,
torch, JAX, …; ``--rounds`` rounds of ``--steps`` steps each, after a warm-up), so both see the same
drift of a shared machine's load; the ratio is the median of the per-round ratios. Every turn
starts with ``TURN_WARMUP`` untimed steps: the first step after the other worker's turn pays a
switch cost that training never pays. Shapes too large
for both workers to be resident at once run one framework after the other (``--sequential`` forces
that). ``--threads N`` pins every worker to N cores (and sets torch's thread count to N).
``--host-memory keep`` (the default) makes every worker, the PyTorch ones too, keep freed host
memory as training does on CPU (``transpose_jax/host_memory.py``); ``system`` leaves glibc's
defaults.

``--json FILE`` writes ``{figure: value}``; ``--out-dir DIR`` also writes ``table.txt`` and
``figures.json`` there. On a GPU (``benchmarks/gpu.sh``) the same code runs on JAX's default
device; ``--dtype bfloat16`` sets the models' compute dtype and ``--pipeline`` adds the forward
latency of the full pipeline (detector + depth network + refinement, ``predict.make_predict_fn``).
``--smoke`` swaps in a tiny model and image (plumbing checks only: its figures mean nothing).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pathlib
import queue
import resource
import statistics
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Mapping, Sequence
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

import common  # noqa: E402  (benchmarks/ on the path above)

#: Training shapes: name -> (batch, height, width).
SHAPES: dict[str, tuple[int, int, int]] = {
    "demo_b2_320x240": (2, 240, 320),
    "paper_b2_640x480": (2, 480, 640),
    "paper_b16_640x480": (16, 480, 640),
}
QUICK_SHAPES = ("demo_b2_320x240",)
SMOKE_SHAPES: dict[str, tuple[int, int, int]] = {"smoke_b2_64x96": (2, 64, 96)}
#: Pipeline forward shapes (``--pipeline``): name -> (batch, height, width).
PIPELINE_SHAPES: dict[str, tuple[int, int, int]] = {
    "b1_640x480": (1, 480, 640),
    "b8_640x480": (8, 480, 640),
}
#: Model sizes: the paper's TransPose-R101 and a tiny one for ``--smoke``.
PAPER_MODEL = dict(num_classes=21, num_queries=21, backbone_depth=101)
SMOKE_MODEL = dict(
    num_classes=3, num_queries=5, backbone_depth=50, backbone_width=8, d_model=32, num_heads=4,
    num_encoder_layers=1, num_decoder_layers=2, ffn_dim=64,
)  # fmt: skip
MAX_OBJECTS, OBJECTS, NUM_POINTS = 8, 4, 500
#: Above this many pixels per batch the JAX and torch workers run one after the other (memory).
INTERLEAVE_MAX_PIXELS = 2 * 480 * 640
#: Untimed steps at the start of every turn. Without them the JAX step right after a torch turn
#: took up to 1.4 s longer on a quiet machine (2.7-3.0 s round medians against 1.96-2.01 s for
#: consecutive JAX turns; a 5 s pause between turns did not help), torch's barely moved.
TURN_WARMUP = 1
#: Peak RSS of the JAX TransPose-R101 train-step worker, measured on CPU: ~1 GB of parameters and
#: optimiser state plus ~13 kB per input pixel of the batch (3.0 GB at 2×320×240); the torch
#: worker needs about half. On a CPU-only machine a shape whose estimate exceeds the available
#: memory is skipped (b16 at 640×480 needs ~65 GB).
RSS_BASE_GB, RSS_PER_PIXEL_GB = 1.0, 13e-6
#: The issue's CPU targets: figure -> (comparison, bound).
TARGETS: dict[str, tuple[str, float]] = {
    "train_step_vs_torch_ratio": (">=", 1.0),
    "backbone_forward_demo_b2_320x240_peak_fraction": (">=", 0.6),
    "train_step_demo_b2_320x240_peak_fraction": (">=", 0.4),
    "matching_share_demo_b2_320x240": ("<=", 0.03),
}
REPLY = "@@ "
#: Dense bfloat16 tensor-core peaks (TFLOP/s) by device-kind substring, for the MFU figure.
NOMINAL_BF16_TFLOPS = {"H200": 989.0, "H100": 989.0, "A100": 312.0, "L4": 121.0}


# ------------------------------------------------------------------------------------ workers


def _pin(threads: int | None) -> None:
    """Restrict this process to the first ``threads`` usable cores (before jax/torch start)."""
    if threads and hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        if threads > len(cores):
            raise ValueError(f"--threads {threads}: only {len(cores)} usable cores")
        os.sched_setaffinity(0, cores[:threads])


def _reply(payload: Mapping[str, Any]) -> None:
    print(REPLY + json.dumps(payload), flush=True)


def _serve(setup: dict[str, Any], one: Any, final: Any) -> None:
    """Answer ``run N`` (a :func:`_turn` of N calls of ``one``) and ``quit`` (final figures) on
    stdin, after ``ready``."""
    _reply({"ready": True, **setup})
    for line in sys.stdin:
        cmd = line.split()
        if cmd and cmd[0] == "run":
            _reply(_turn(one, int(cmd[1])))
        elif cmd and cmd[0] == "quit":
            _reply({**final(), "peak_rss_mb": common.peak_rss_mb()})
            return
        else:
            raise ValueError(f"worker: unknown command {line!r}")


def _turn(one: Any, n: int) -> dict[str, Any]:
    """``TURN_WARMUP`` untimed calls of ``one()``, then ``n`` timed ones: their seconds, and the
    minor page faults and system CPU seconds per timed call (``getrusage``)."""
    for _ in range(TURN_WARMUP):
        one()
    before = resource.getrusage(resource.RUSAGE_SELF)
    times = list(common.time_call(one, repeats=n, warmup=0).samples)
    after = resource.getrusage(resource.RUSAGE_SELF)
    return dict(
        times=times, faults=(after.ru_minflt - before.ru_minflt) / n,
        sys_s=(after.ru_stime - before.ru_stime) / n,
    )  # fmt: skip


def _model_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return dict(SMOKE_MODEL if args.smoke else PAPER_MODEL)


def jax_train_worker(args: argparse.Namespace) -> None:
    """The project's jitted train step on a synthetic batch; also backbone forward and matching."""
    import jax
    import numpy as np

    from transpose_jax import matching, train
    from transpose_jax.config import default_config
    from transpose_jax.models.resnet import ResNet

    b, h, w = args.shape
    model = _model_kwargs(args)
    config = default_config()
    config.model.update(dict(model, dtype=args.dtype))
    config.data.image_size = (h, w)
    config.data.batch_size = b
    config.data.max_objects = MAX_OBJECTS
    config.data.num_points = NUM_POINTS
    task = train.build_task(config)
    mesh = train.make_mesh(jax.devices()[:1])
    batch, models = common.synthetic_batch(
        b, (h, w), num_classes=model["num_classes"], max_objects=MAX_OBJECTS, objects=OBJECTS,
        num_points=NUM_POINTS,
    )  # fmt: skip
    dbatch, dmodels = train.device_batch(batch, mesh), train.device_models(models, mesh)
    state = train.init_state(task, mesh)
    step = train.make_train_step(config, task=task, mesh=mesh)
    start = time.perf_counter()
    compiled = step.lower(state, dbatch, dmodels).compile()
    compile_s = time.perf_counter() - start
    flops = common.compiled_flops(compiled)
    holder = {"state": state}

    def one() -> None:
        holder["state"], metrics = compiled(holder["state"], dbatch, dmodels)
        jax.block_until_ready(metrics)
        loss = float(metrics["loss"])
        if not np.isfinite(loss):
            raise FloatingPointError(f"JAX train step: loss {loss} at shape {args.shape}")

    for _ in range(args.warmup):
        one()

    def final() -> dict[str, float]:
        backbone = ResNet(
            model["backbone_depth"], model.get("backbone_width", 64), dtype=args.dtype
        )
        image = dbatch["image"]
        variables = jax.jit(backbone.init)(jax.random.key(0), image[:1])
        fwd = jax.jit(backbone.apply).lower(variables, image).compile()
        # The forward alternates with the matmul peak in this process, so that its fraction of
        # the peak is taken under the same drift of the machine (up to 1.5x within a suite run).
        n = 512 if args.smoke else (1024 if args.quick else 2048)
        rng = np.random.default_rng(0)
        # the peak of the forward's own dtype, as peak_worker takes it (bfloat16 on a GPU)
        dtype = peak_dtype(args)
        a, b_ = (jax.numpy.asarray(rng.standard_normal((n, n)), dtype) for _ in "ab")
        dot = jax.jit(jax.numpy.dot)
        timings = common.interleave(
            {"forward": lambda: fwd(variables, image), "matmul": lambda: dot(a, b_)}, rounds=5
        )
        backbone_flops = common.compiled_flops(fwd)
        fractions = [
            (backbone_flops / f) / (2 * n**3 / m)
            for f, m in zip(timings["forward"].samples, timings["matmul"].samples, strict=True)
        ]
        layers = model.get("num_decoder_layers", 6)
        rng = np.random.default_rng(1)
        cost = jax.numpy.asarray(
            rng.uniform(size=(layers, b, model["num_queries"], MAX_OBJECTS)), jax.numpy.float32
        )
        match = jax.jit(lambda c, v: matching.hungarian_match(c, v))
        match_s = common.time_call(lambda: match(cost, dbatch["valid"]), repeats=20).median
        return dict(
            compile_s=compile_s, flops=flops, backbone_flops=backbone_flops,
            backbone_s=timings["forward"].median,
            backbone_peak_gflops=2 * n**3 / timings["matmul"].median / 1e9,
            backbone_peak_fraction=statistics.median(fractions), match_s=match_s,
        )  # fmt: skip

    device = jax.devices()[0]
    _serve({"device": str(device), "device_kind": device.device_kind}, one, final)


def torch_train_worker(args: argparse.Namespace) -> None:
    """The PyTorch reference's train step on the same synthetic batch."""
    import torch
    import torch_reference as tr

    if args.threads:
        torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    b, h, w = args.shape
    model_kwargs = _model_kwargs(args)
    torch.manual_seed(0)
    model = tr.TransPose(**model_kwargs).to(device)
    batch, models = common.synthetic_batch(
        b, (h, w), num_classes=model_kwargs["num_classes"], max_objects=MAX_OBJECTS,
        objects=OBJECTS, num_points=NUM_POINTS,
    )  # fmt: skip
    tbatch = {k: v.to(device) for k, v in tr.to_torch_batch(batch).items()}
    tmodels = {k: torch.from_numpy(v).to(device) for k, v in models.items()}
    step = tr.TrainStep(model)

    def one() -> None:
        loss = step(tbatch, tmodels)
        if loss != loss:
            raise FloatingPointError(f"torch train step: loss is NaN at shape {args.shape}")

    for _ in range(args.warmup):
        one()

    _serve({"threads": torch.get_num_threads(), "device": device}, one, dict)


def peak_dtype(args: argparse.Namespace) -> str:
    """The dtype of the matmul peaks that the fractions divide by: bfloat16 for a ``--dtype
    bfloat16`` run off the CPU (whose bfloat16 matmuls are no faster), else float32."""
    import jax

    return "bfloat16" if args.dtype == "bfloat16" and jax.default_backend() != "cpu" else "float32"


def peak_worker(args: argparse.Namespace) -> None:
    """The matmul peak, printed as one reply."""
    import jax

    n = 512 if args.smoke else (1024 if args.quick else 2048)
    dtype = peak_dtype(args)
    gflops = common.matmul_peak(n, repeats=5, dtype=dtype)
    _reply({"gflops": gflops, "n": n, "dtype": dtype, "backend": jax.default_backend()})


def pipeline_worker(args: argparse.Namespace) -> None:
    """Forward latency of detector + depth network + refinement (``predict.make_predict_fn``)."""
    import jax
    import jax.numpy as jnp

    from transpose_jax import predict
    from transpose_jax.models.depth import DepthNetwork
    from transpose_jax.models.detector import TransPose

    b, h, w = args.shape
    model = _model_kwargs(args)
    detector = TransPose(**model, dtype=args.dtype)
    depth_kwargs = {k: model[k] for k in ("backbone_depth", "backbone_width") if k in model}
    depth_net = DepthNetwork(**depth_kwargs, dtype=args.dtype)
    batch, _ = common.synthetic_batch(b, (h, w), num_classes=model["num_classes"])
    image, K = jnp.asarray(batch["image"]), jnp.asarray(batch["K"])
    key = jax.random.key(0)
    variables = dict(
        detector=jax.jit(lambda k: detector.init(k, image[:1], None, K=K[:1]))(key),
        depth=jax.jit(lambda k: depth_net.init(k, image[:1]))(key),
        w1=jnp.full((model["num_classes"],), 0.5),
        depth_offset=jnp.zeros((model["num_classes"],)),
    )
    fn = predict.make_predict_fn(detector, depth_net)
    start = time.perf_counter()
    compiled = fn.lower(variables, image, K).compile()
    compile_s = time.perf_counter() - start
    timing = common.time_call(lambda: compiled(variables, image, K), repeats=args.steps, warmup=1)
    _reply(dict(seconds=timing.median, compile_s=compile_s, peak_rss_mb=common.peak_rss_mb()))


def area_worker(args: argparse.Namespace) -> None:
    """Run ``bench_<area>.main(quick)``; its prints go to the console, its figures to a reply."""
    module = importlib.import_module(f"bench_{args.area}")
    figures = module.main(args.quick)
    if not isinstance(figures, Mapping):
        raise TypeError(f"bench_{args.area}.main returned {type(figures).__name__}, not a dict")
    bad = sorted(k for k, v in figures.items() if not isinstance(v, int | float))
    if bad:
        raise TypeError(f"bench_{args.area}.main: non-numeric figure(s) {', '.join(bad)}")
    _reply(
        {"figures": {k: float(v) for k, v in figures.items()}, "peak_rss_mb": common.peak_rss_mb()}
    )


WORKERS = {
    "jax-train": jax_train_worker,
    "torch-train": torch_train_worker,
    "peak": peak_worker,
    "pipeline": pipeline_worker,
    "area": area_worker,
}


# ----------------------------------------------------------------------------------- the driver


class WorkerError(RuntimeError):
    """A worker process failed, timed out or answered out of protocol."""


class Worker:
    """A worker subprocess of this script, spoken to over its stdin/stdout."""

    def __init__(self, kind: str, args: argparse.Namespace, extra: Sequence[str] = ()) -> None:
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--worker", kind]
        cmd += ["--dtype", args.dtype, "--warmup", str(args.warmup), "--steps", str(args.steps)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        cmd += ["--host-memory", args.host_memory]
        for flag in ("quick", "smoke"):
            if getattr(args, flag):
                cmd.append(f"--{flag}")
        self.kind = f"{kind} {' '.join(extra)}".strip()
        self.proc = subprocess.Popen(
            [*cmd, *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put("")  # end of output

    def read(self, timeout: float) -> dict[str, Any]:
        """The next reply; other output lines are echoed to stdout."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0))
            except queue.Empty:
                self.kill()
                raise WorkerError(f"{self.kind}: no reply within {timeout:.0f} s") from None
            if not line:
                code = self.proc.wait()
                raise WorkerError(f"{self.kind}: exited with status {code} before replying")
            if line.startswith(REPLY):
                return json.loads(line[len(REPLY) :])
            print(line, end="", flush=True)

    def ask(self, command: str, timeout: float) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self.read(timeout)

    def close(self, timeout: float) -> dict[str, Any]:
        reply = self.ask("quit", timeout)
        self.proc.wait(timeout=60)
        return reply

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def area_names(args: argparse.Namespace) -> list[str]:
    """The ``bench_<area>`` names ``--areas`` selects (default: every one in benchmarks/).

    Raises:
      SystemExit: a name with no ``benchmarks/bench_<name>.py``.
    """
    names = sorted(p.stem[len("bench_") :] for p in HERE.glob("bench_*.py"))
    if args.areas is None:
        return names
    unknown = sorted(set(args.areas) - set(names))
    if unknown:
        raise SystemExit(f"--areas: no benchmarks/bench_<area>.py for {', '.join(unknown)}; "
                         f"found {', '.join(names)}")  # fmt: skip
    return [n for n in names if n in args.areas]


def selected_shapes(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """The train-step and pipeline shape names this run measures (``--shapes``, ``--quick``,
    ``--smoke``, ``--pipeline``, ``--pipeline-shapes``), checked before anything runs.

    Raises:
      SystemExit: a name in ``--shapes`` or ``--pipeline-shapes`` that is not a shape of this
        mode (``SHAPES`` / ``PIPELINE_SHAPES``, or ``SMOKE_SHAPES`` with ``--smoke``).
    """
    shapes = SMOKE_SHAPES if args.smoke else SHAPES
    names = list(shapes) if args.shapes is None else args.shapes
    if args.quick and args.shapes is None and not args.smoke:
        names = list(QUICK_SHAPES)
    unknown = sorted(set(names) - set(shapes))
    if unknown:
        raise SystemExit(f"--shapes: unknown {', '.join(unknown)}; choose from {', '.join(shapes)}")
    pipeline = (not args.quick) if args.pipeline is None else args.pipeline
    pipeline_shapes = SMOKE_SHAPES if args.smoke else PIPELINE_SHAPES
    pipeline_names = args.pipeline_shapes or (list(pipeline_shapes) if pipeline else [])
    unknown = sorted(set(pipeline_names) - set(pipeline_shapes))
    if unknown:
        raise SystemExit(f"--pipeline-shapes: unknown {', '.join(unknown)}; choose from "
                         f"{', '.join(pipeline_shapes)}")  # fmt: skip
    return names, pipeline_names


def run_areas(args: argparse.Namespace, figures: dict[str, float], errors: list[str]) -> None:
    """Each ``bench_<area>.py`` in its own process; figures prefixed ``<area>_``."""
    for name in area_names(args):
        print(f"\n=== bench_{name}.py{' --quick' if args.quick else ''}", flush=True)
        start = time.perf_counter()
        worker = Worker("area", args, ["--area", name])
        try:
            reply = worker.read(args.area_timeout)
            worker.proc.wait(timeout=60)
        except WorkerError as e:
            errors.append(str(e))
            continue
        figures.update({f"{name}_{k}": v for k, v in reply["figures"].items()})
        figures[f"{name}_peak_rss_mb"] = reply["peak_rss_mb"]
        figures[f"{name}_wall_s"] = time.perf_counter() - start


def _median_ratio(torch_rounds: list[list[float]], jax_rounds: list[list[float]]) -> float:
    return statistics.median(
        statistics.median(t) / statistics.median(j)
        for t, j in zip(torch_rounds, jax_rounds, strict=True)
    )


def compare_train_step(
    name: str, shape: tuple[int, int, int], args: argparse.Namespace, figures: dict[str, float]
) -> None:
    """JAX and torch train steps on one shape, interleaved (or one after the other)."""
    b, h, w = shape
    extra = ["--shape", f"{b},{h},{w}"]
    sequential = args.sequential or b * h * w > INTERLEAVE_MAX_PIXELS
    how = "one after the other" if sequential else "interleaved"
    print(f"\n=== train step {name}: JAX vs PyTorch, {args.rounds} rounds x {args.steps} steps "
          f"({how})", flush=True)  # fmt: skip
    timeout = args.step_timeout
    jax_w = Worker("jax-train", args, extra)
    jax_ready = jax_w.read(timeout * (args.warmup + 1) + 600)
    jax_rounds: list[list[float]] = []
    torch_rounds: list[list[float]] = []
    turns: dict[str, list[dict[str, Any]]] = {"jax": [], "torch": []}
    torch_w = None
    if not args.skip_torch and not sequential:
        torch_w = Worker("torch-train", args, extra)
        torch_w.read(timeout * (args.warmup + 1) + 120)
    try:
        for r in range(args.rounds):
            order = ("jax", "torch") if r % 2 == 0 else ("torch", "jax")
            for who in order:
                if who == "jax":
                    turns["jax"].append(jax_w.ask(f"run {args.steps}", timeout * args.steps))
                    jax_rounds.append(turns["jax"][-1]["times"])
                elif torch_w is not None:
                    turns["torch"].append(torch_w.ask(f"run {args.steps}", timeout * args.steps))
                    torch_rounds.append(turns["torch"][-1]["times"])
                time.sleep(args.pause)  # let the other framework's spinning threads go idle
            line = f"  round {r + 1}: jax {statistics.median(jax_rounds[-1]):.3f} s"
            if torch_rounds:
                line += f", torch {statistics.median(torch_rounds[-1]):.3f} s"
            print(line, flush=True)
        jax_final = jax_w.close(timeout + 600)
        if torch_w is not None:
            torch_final = torch_w.close(60)
        elif not args.skip_torch:
            torch_w = Worker("torch-train", args, extra)
            torch_w.read(timeout * (args.warmup + 1) + 120)
            for r in range(args.rounds):
                turns["torch"].append(torch_w.ask(f"run {args.steps}", timeout * args.steps))
                torch_rounds.append(turns["torch"][-1]["times"])
                print(f"  torch round {r + 1}: {statistics.median(torch_rounds[-1]):.3f} s")
            torch_final = torch_w.close(60)
    finally:
        jax_w.kill()
        if torch_w is not None:
            torch_w.kill()
    key = f"train_step_{name}"
    jax_s = statistics.median(t for r in jax_rounds for t in r)
    figures[f"{key}_jax_s"] = jax_s
    figures[f"{key}_compile_s"] = jax_final["compile_s"]
    figures[f"{key}_gflop"] = jax_final["flops"] / 1e9
    figures[f"{key}_gflops"] = jax_final["flops"] / 1e9 / jax_s
    figures[f"{key}_jax_peak_rss_mb"] = jax_final["peak_rss_mb"]
    for who, rounds in (("jax", jax_rounds), ("torch", torch_rounds)):
        if turns[who]:  # page faults and the kernel's share of a step (host_memory.py)
            step_s = statistics.median(t for r in rounds for t in r)
            figures[f"{key}_{who}_faults_per_step"] = statistics.median(
                t["faults"] for t in turns[who]
            )
            figures[f"{key}_{who}_sys_share"] = (
                statistics.median(t["sys_s"] for t in turns[who]) / step_s
            )
    backbone_gflops = jax_final["backbone_flops"] / 1e9 / jax_final["backbone_s"]
    figures[f"backbone_forward_{name}_s"] = jax_final["backbone_s"]
    figures[f"backbone_forward_{name}_gflops"] = backbone_gflops
    figures[f"matmul_peak_beside_backbone_{name}_gflops"] = jax_final["backbone_peak_gflops"]
    figures[f"backbone_forward_{name}_peak_fraction"] = jax_final["backbone_peak_fraction"]
    figures[f"matching_{name}_s"] = jax_final["match_s"]
    figures[f"matching_share_{name}"] = jax_final["match_s"] / jax_s
    nominal = [v for k, v in NOMINAL_BF16_TFLOPS.items() if k in jax_ready.get("device_kind", "")]
    if nominal and not jax_ready["device"].startswith("cpu"):
        figures[f"{key}_mfu"] = jax_final["flops"] / jax_s / (nominal[0] * 1e12)
    if torch_rounds:
        figures[f"{key}_torch_s"] = statistics.median(t for r in torch_rounds for t in r)
        figures[f"{key}_vs_torch_ratio"] = _median_ratio(torch_rounds, jax_rounds)
        figures[f"{key}_torch_peak_rss_mb"] = torch_final["peak_rss_mb"]
    print(f"  JAX device: {jax_ready['device']} ({jax_ready['device_kind']})", flush=True)


def measure_pipeline(
    name: str, shape: tuple[int, int, int], args: argparse.Namespace, figures: dict[str, float]
) -> None:
    b, h, w = shape
    print(f"\n=== pipeline forward {name}", flush=True)
    worker = Worker("pipeline", args, ["--shape", f"{b},{h},{w}"])
    try:
        reply = worker.read(args.step_timeout * (args.steps + 2) + 900)
    finally:
        worker.kill()
    figures[f"pipeline_{name}_s"] = reply["seconds"]
    figures[f"pipeline_{name}_images_per_s"] = b / reply["seconds"]
    figures[f"pipeline_{name}_compile_s"] = reply["compile_s"]
    figures[f"pipeline_{name}_peak_rss_mb"] = reply["peak_rss_mb"]


def add_peak_fractions(figures: dict[str, float]) -> None:
    """``<x>_peak_fraction`` = ``<x>_gflops`` / the better of the two matmul peaks measured in
    this run (at its start and end: the conservative denominator on a machine whose load
    drifts), unless the worker measured it already against a peak taken beside it (the backbone
    forward, round by round: ``matmul_peak_beside_backbone_<shape>_gflops``); the headline
    ``train_step_vs_torch_ratio`` is the first shape's ratio."""
    peak = max(figures.get("matmul_peak_gflops", 0.0), figures.get("matmul_peak_end_gflops", 0.0))
    if peak:
        for key in [k for k in figures if k.endswith("_gflops") and k != "matmul_peak_gflops"]:
            if key.startswith(("train_step_", "backbone_forward_")):
                figures.setdefault(key[: -len("gflops")] + "peak_fraction", figures[key] / peak)
    ratios = [k for k in figures if k.startswith("train_step_") and k.endswith("_vs_torch_ratio")]
    if ratios:
        figures["train_step_vs_torch_ratio"] = figures[ratios[0]]


def _unit(key: str) -> str:
    for suffix, unit in (
        ("_ratio", "x"), ("_fraction", "of peak"), ("_mfu", "of bf16 peak"), ("_share", "of step"),
        ("_gflops", "GFLOP/s"), ("_gflop", "GFLOP"), ("_mb", "MiB"), ("_ms", "ms"), ("_us", "us"),
        ("_per_s", "1/s"), ("_per_step", "1/step"), ("_s", "s"),
    ):  # fmt: skip
        if key.endswith(suffix) or (suffix == "_share" and "_share_" in key):
            return unit
    return ""


def build_table(
    figures: Mapping[str, float], targets: Mapping[str, tuple[str, float]] = TARGETS
) -> str:
    """The printed table: cross-framework figures first, then each area's, with target checks.

    Rows are ``figure, value, unit, target``; the target column reads ``>= 1.0 ok`` or
    ``>= 1.0 MISSED`` for the figures in ``targets`` that are present.
    """
    own = ("matmul_", "train_step_", "backbone_forward_", "matching_", "pipeline_")
    first = sorted(k for k in figures if k.startswith(own))
    rest = sorted(k for k in figures if k not in first)
    rows = []
    for key in first + rest:
        value = figures[key]
        target = ""
        if key in targets:
            op, bound = targets[key]
            met = value >= bound if op == ">=" else value <= bound
            target = f"{op} {bound:g} {'ok' if met else 'MISSED'}"
        rows.append((key, float(value), _unit(key), target))
    return common.format_table(rows, ("figure", "value", "unit", "target"))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.worker:
        _pin(args.threads)
        if args.host_memory == "keep":  # both frameworks under the same C-library setting
            from transpose_jax import host_memory

            host_memory.keep_freed_memory()
        WORKERS[args.worker](args)
        return 0
    try:
        _pin(args.threads)
    except ValueError as e:
        parser.error(str(e))
    area_names(args)  # every selection checked before the first (minutes-long) area runs
    names, pipeline_names = selected_shapes(args)
    started = time.perf_counter()
    print("benchmark environment:")
    env = common.environment()
    common.print_environment(env)
    print(f"  host memory: {args.host_memory} (every worker, JAX and PyTorch alike)")
    load, usable = float(env.get("loadavg_1m", 0)), int(env.get("usable_cores", 1))
    if load > usable and args.threads != 1:
        print(f"WARNING: load average {load:.1f} > {usable} usable cores: timings are noisy, and "
              "multi-threaded PyTorch (OpenMP barriers) suffers far more from a busy machine than "
              "XLA's thread pool; compare ratios at --threads 1 as well")  # fmt: skip
    figures: dict[str, float] = {}
    errors: list[str] = []
    skipped: list[str] = []
    if not args.skip_areas:
        run_areas(args, figures, errors)
    shapes = SMOKE_SHAPES if args.smoke else SHAPES
    pipeline_shapes = SMOKE_SHAPES if args.smoke else PIPELINE_SHAPES
    try:
        figures["matmul_peak_gflops"] = _peak(args)
        for name in names:
            need = _train_memory_gb(shapes[name], args)
            have = _available_memory_gb()
            on_cpu = os.environ.get("JAX_PLATFORMS") == "cpu" or not os.path.exists(
                "/dev/nvidiactl"
            )
            if on_cpu and need > have:
                skipped.append(f"train step {name}: needs ~{need:.0f} GB, {have:.0f} GB available")
                print(f"\n=== SKIPPED {skipped[-1]}", flush=True)
                continue
            compare_train_step(name, shapes[name], args, figures)
        for name in pipeline_names:
            measure_pipeline(name, pipeline_shapes[name], args, figures)
        figures["matmul_peak_end_gflops"] = _peak(args)
    except WorkerError as e:
        errors.append(str(e))
        traceback.print_exc()
    add_peak_fractions(figures)
    figures["suite_wall_s"] = time.perf_counter() - started
    table = build_table(figures)
    kind = "smoke (plumbing only)" if args.smoke else ("quick" if args.quick else "full")
    header = f"figures ({kind} run; loadavg {env.get('loadavg_1m')})"
    print(f"\n{header}\n{table}")
    if skipped:
        print("\nSKIPPED (memory):\n  " + "\n  ".join(skipped))
    if errors:
        print("\nFAILED parts:\n  " + "\n  ".join(errors))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(figures, indent=1, sort_keys=True))
    if args.out_dir:
        out = pathlib.Path(args.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        env_lines = "\n".join(f"{k}: {v}" for k, v in env.items())
        (out / "table.txt").write_text(f"{env_lines}\n\n{header}\n{table}\n")
        (out / "figures.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    return 1 if errors else 0


def _train_memory_gb(shape: tuple[int, int, int], args: argparse.Namespace) -> float:
    """Estimated peak memory of the train-step workers resident at once (see RSS_PER_PIXEL_GB)."""
    b, h, w = shape
    jax_gb = RSS_BASE_GB + RSS_PER_PIXEL_GB * b * h * w
    both = not args.skip_torch and not args.sequential and b * h * w <= INTERLEAVE_MAX_PIXELS
    return jax_gb * (1.5 if both else 1.0)


def _available_memory_gb() -> float:
    """MemAvailable of /proc/meminfo in GB (infinite where it cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("inf")


def _peak(args: argparse.Namespace) -> float:
    worker = Worker("peak", args)
    try:
        return worker.read(600)["gflops"]
    finally:
        worker.kill()


def _shape(text: str) -> tuple[int, int, int]:
    try:
        b, h, w = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shape: expected B,H,W, got {text!r}") from None
    return b, h, w


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small shapes only (under 5 minutes)")
    p.add_argument("--json", help="write {figure: value} to this file")
    p.add_argument("--out-dir", help="also write table.txt and figures.json here")
    p.add_argument("--areas", type=lambda s: [a for a in s.split(",") if a],
                   help="comma-separated bench_<area> names to run (default: all)")  # fmt: skip
    p.add_argument("--skip-areas", action="store_true", help="only the cross-framework figures")
    p.add_argument("--skip-torch", action="store_true", help="no PyTorch reference")
    p.add_argument("--shapes", type=lambda s: s.split(","), help=f"subset of {', '.join(SHAPES)}")
    p.add_argument("--rounds", type=common.at_least(1), default=3,
                   help="JAX/torch alternations (default 3)")  # fmt: skip
    p.add_argument("--steps", type=common.at_least(1), default=2,
                   help="timed steps per round (default 2)")  # fmt: skip
    p.add_argument("--warmup", type=common.at_least(0), default=1,
                   help="untimed steps after compiling")  # fmt: skip
    p.add_argument("--pause", type=common.at_least(0, float), default=0.3,
                   help="seconds between turns")  # fmt: skip
    p.add_argument("--threads", type=common.at_least(1), help="pin every worker to this many cores")
    p.add_argument("--sequential", action="store_true", help="never interleave the frameworks")
    p.add_argument("--host-memory", choices=("keep", "system"), default="keep",
                   help="keep: every worker keeps freed buffers (transpose_jax/host_memory.py, "
                        "what training does on CPU); system: the C library's defaults")  # fmt: skip
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                   help="compute dtype of the JAX models (parameters stay float32)")  # fmt: skip
    p.add_argument("--pipeline", action=argparse.BooleanOptionalAction, default=None,
                   help="full-pipeline forward (default: on; off with --quick)")  # fmt: skip
    p.add_argument("--pipeline-shapes", type=lambda s: s.split(","),
                   help=f"subset of {', '.join(PIPELINE_SHAPES)}")  # fmt: skip
    p.add_argument("--smoke", action="store_true", help="tiny model and image: plumbing only")
    p.add_argument("--area-timeout", type=common.at_least(0, float, strict=True), default=900,
                   help="seconds per bench_<area>")  # fmt: skip
    p.add_argument("--step-timeout", type=common.at_least(0, float, strict=True), default=300,
                   help="seconds per train step")  # fmt: skip
    p.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    p.add_argument("--area", help=argparse.SUPPRESS)
    p.add_argument("--shape", type=_shape, help=argparse.SUPPRESS)
    return p


if __name__ == "__main__":
    sys.exit(main())
