"""What inference reads of a checkpoint: the whole train state against the arrays it uses.

``bin/evaluate``, ``bin/predict`` and ``config.train.init_<network>`` restore a run's checkpoint
through ``run_files.restore_networks``, which reads the step, the batch statistics and the
parameters (or, with ``optimizer.ema_decay``, their average) and leaves Adam's two moments and
the other copy unread (``Checkpointer.restore(only=run_files.inference_arrays(...))``). Per
config (both networks) and with or without the average: the MiB of the train state, the MiB
inference reads, and the median wall time of a full and a partial restore of a checkpoint of
random arrays of those shapes, written once to a temporary folder and read round-robin.

    python benchmarks/bench_restore.py [--quick] [--rounds N]

``--quick`` measures ``configs/tiny.py`` only (seconds); the default adds ``fruit_long`` and the
paper's ``ycbv_paper`` (1.6 GiB with the average: about 6 GiB of memory and disk at the peak).
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile

import jax
import numpy as np
import orbax.checkpoint as ocp

from transpose_jax import run_files
from transpose_jax import train as train_lib
from transpose_jax.checkpoint import Checkpointer
from transpose_jax.config import load_config

REPO = pathlib.Path(__file__).resolve().parents[1]


def _mib(tree) -> float:
    return sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)) / 2**20


def _random_like(abstract, seed: int):
    """Arrays of ``abstract``'s shapes and dtypes: normal floats (not zeros, which compress)."""
    rng = np.random.default_rng(seed)

    def one(x):
        if np.issubdtype(x.dtype, np.floating):
            return rng.standard_normal(x.shape, dtype=np.float32).astype(x.dtype)
        return np.zeros(x.shape, x.dtype)

    return jax.tree.map(one, abstract)


def measure(config_name: str, ema: bool, rounds: int) -> dict[str, float]:
    """The sizes and restore times of one config: ``{state_mib, inference_mib, full_s,
    partial_s}``."""
    import common  # benchmarks/, this script's folder

    settings = ["train.stage=both", *(["optimizer.ema_decay=0.999"] if ema else [])]
    config = load_config(REPO / "configs" / f"{config_name}.py", settings)
    task = train_lib.build_task(config, for_training=False)
    abstract = train_lib.abstract_state(task, train_lib.make_mesh(jax.local_devices()[:1]))
    only = run_files.inference_arrays(ema)
    with tempfile.TemporaryDirectory() as folder:
        ckpt = Checkpointer(pathlib.Path(folder) / "ck", keep=1, async_save=False)
        ckpt.save(1, _random_like(abstract, 0), {})
        ckpt.close()
        reader = Checkpointer(pathlib.Path(folder) / "ck", keep=1, read_only=True)
        times = common.interleave(
            {
                "full": lambda: reader.restore(abstract)[0],
                "partial": lambda: reader.restore(abstract, only=only)[0],
            },
            rounds=rounds,
        )
        partial = reader.restore(abstract, only=only)[0]
        reader.close()
    read = [x for x in jax.tree.leaves(partial) if x is not ocp.PLACEHOLDER]
    return dict(state_mib=_mib(abstract), inference_mib=_mib(read),
                full_s=times["full"].median, partial_s=times["partial"].median)  # fmt: skip


def main(quick: bool, rounds: int | None = None) -> dict[str, float]:
    """Measure, print the table, return its figures (``<config>[_ema]_<figure>``).

    Raises:
      ValueError: ``rounds`` < 1.
    """
    import common

    rounds = (2 if quick else 3) if rounds is None else rounds
    if rounds < 1:
        raise ValueError(f"bench_restore: rounds must be >= 1, got {rounds}")
    names = ["tiny"] if quick else ["tiny", "fruit_long", "ycbv_paper"]
    rows, figures = [], {}
    for name in names:
        for ema in (False, True):
            got = measure(name, ema, rounds)
            key = f"{name}{'_ema' if ema else ''}"
            figures.update({f"{key}_{k}": v for k, v in got.items()})
            figures[f"{key}_read_fraction"] = got["inference_mib"] / got["state_mib"]
            figures[f"{key}_restore_speedup"] = got["full_s"] / got["partial_s"]
            rows.append([key, got["state_mib"], got["inference_mib"],
                         got["inference_mib"] / got["state_mib"], got["full_s"],
                         got["partial_s"], got["full_s"] / got["partial_s"]])  # fmt: skip
    print(f"checkpoint restore, both networks; median of {rounds} interleaved rounds")
    header = ["config", "state MiB", "inference MiB", "read fraction", "full s", "partial s",
              "speed-up"]  # fmt: skip
    print(common.format_table(rows, header))
    return figures


if __name__ == "__main__":
    import common  # benchmarks/, this script's folder, is on the path

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="configs/tiny.py only")
    parser.add_argument("--rounds", type=common.at_least(1), default=None,
                        help="interleaved restores of each kind")  # fmt: skip
    args = parser.parse_args()
    main(args.quick, args.rounds)
