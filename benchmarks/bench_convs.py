"""Backward pass of single ResNet-101 convolutions: autodiff of ``lax.conv`` vs the backbone's own.

``transpose_jax.models.resnet`` computes conv weight gradients by hand (``conv1x1``, every 1×1:
``matmul.weight_gradient``; ``conv_kxk``: nine tap matmuls, from ``TAP_GRAD_MIN_MACS``
multiply-adds per tap up).
This measures, per layer shape of ResNet-101 at the demo (320×240) and paper (640×480) sizes,
batch 2, the time of the input + weight gradient (``jax.vjp`` of the conv) for

- ``lax``: autodiff of ``lax.conv_general_dilated`` (what a plain ``nn.Conv`` does);
- ``einsum`` (1×1 only): autodiff of the einsum over channels;
- ``resnet``: what ``resnet.Conv`` runs for that shape (the einsum / ``lax`` below the threshold).

Timed round-robin (``common.interleave``), medians; the figures are ms and the speed-up of
``resnet`` over ``lax``. ``python benchmarks/bench_convs.py [--quick]`` (quick: 320×240 only).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import common

from transpose_jax.models import resnet

#: (name, stride-8 height/width divisor, C_in, C_out, kernel, stride): layers 2–4 of ResNet-101.
LAYERS = (
    ("l2_3x3_128", 1, 128, 128, 3, 1),
    ("l3_3x3_256", 2, 256, 256, 3, 1),
    ("l4_3x3_512", 4, 512, 512, 3, 1),
    ("l3_first_3x3s2_256", 1, 256, 256, 3, 2),
    ("l2_1x1_512_128", 1, 512, 128, 1, 1),
    ("l3_1x1_1024_256", 2, 1024, 256, 1, 1),
    ("l3_1x1_256_1024", 2, 256, 1024, 1, 1),
    ("l3_down_1x1s2_512_1024", 1, 512, 1024, 1, 2),
)
SIZES = {"320x240": (30, 40), "640x480": (60, 80)}  # the stride-8 feature map (layer2)


def _lax(stride: int, pad: int):
    def conv(x, w):
        return lax.conv_general_dilated(
            x, w, (stride, stride), ((pad, pad), (pad, pad)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )  # fmt: skip

    return conv


def _einsum(stride: int):
    def conv(x, w):
        return jnp.einsum("bhwc,cd->bhwd", x[:, ::stride, ::stride], w[0, 0])

    return conv


def _resnet(k: int, stride: int, positions: int, channels: int):
    """What ``resnet.Conv`` runs for this kernel size, output-position count and C_in·C_out."""
    if k == 1:
        return lambda x, w: resnet.conv1x1(x, w[0, 0], stride)
    if positions * channels >= resnet.TAP_GRAD_MIN_MACS:
        return lambda x, w: resnet.conv_kxk(x, w, stride, 1)
    return _lax(stride, k // 2)


def case(size: str, layer: tuple, rounds: int) -> dict[str, float]:
    """ms of dX + dW per implementation for one layer shape, batch 2."""
    _, div, c_in, c_out, k, stride = layer
    h8, w8 = SIZES[size]
    h, w = -(-h8 // div), -(-w8 // div)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, h, w, c_in)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((k, k, c_in, c_out)) * 0.05, jnp.float32)
    positions = 2 * -(-h // stride) * -(-w // stride)
    impls = {"lax": _lax(stride, k // 2), "resnet": _resnet(k, stride, positions, c_in * c_out)}
    if k == 1:
        impls["einsum"] = _einsum(stride)
    g = jnp.asarray(rng.standard_normal(impls["lax"](x, kernel).shape), jnp.float32)
    fns = {
        n: jax.jit(lambda x, w, f=f: jax.vjp(f, x, w)[1](g)).lower(x, kernel).compile()
        for n, f in impls.items()
    }
    timings = common.interleave({n: (lambda f=f: f(x, kernel)) for n, f in fns.items()},
                                rounds=rounds)  # fmt: skip
    out = {f"{n}_ms": 1e3 * t.median for n, t in timings.items()}
    out["speedup"] = out["lax_ms"] / out["resnet_ms"]
    return out


def main(quick: bool = False) -> dict[str, float]:
    """Print the table; figures ``<size>_<layer>_{lax,einsum,resnet}_ms`` and ``..._speedup``."""
    rounds = 5 if quick else 9
    sizes = ["320x240"] if quick else list(SIZES)
    figures: dict[str, float] = {}
    rows = []
    for size in sizes:
        for layer in LAYERS:
            r = case(size, layer, rounds)
            rows.append((size, layer[0], r["lax_ms"], r.get("einsum_ms", float("nan")),
                         r["resnet_ms"], r["speedup"]))  # fmt: skip
            figures.update({f"{size}_{layer[0]}_{k}": v for k, v in r.items()})
    print("conv input+weight gradient, batch 2, ms (median, interleaved)")
    print(common.format_table(rows, ("size", "layer", "lax", "einsum", "resnet", "lax/resnet")))
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="320x240 shapes only")
    main(parser.parse_args().quick)
