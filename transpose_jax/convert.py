"""PyTorch weights → Flax variables: torchvision ResNets and the official DETR checkpoints.

The paper starts from a COCO-pretrained DETR (TransPose, arXiv 2307.05561, Sec. IV-B); this module
is how a run starts from it, or from an ImageNet ResNet for the depth network. Two input layouts:

- torchvision ResNet state dict (``conv1.weight``, ``bn1.running_mean``, ``layer1.0.conv1.weight``,
  ``layer1.0.downsample.0.weight``, ``fc.*``) → :class:`~transpose_jax.models.resnet.ResNet`
  variables (``fc`` and ``num_batches_tracked`` are dropped);
- DETR (``{"model": state_dict}`` with ``backbone.0.body.*``, ``input_proj``,
  ``transformer.encoder/decoder.*``, ``query_embed``, ``class_embed``, ``bbox_embed``) →
  :class:`~transpose_jax.models.detector.TransPose` variables.

Mapping is by name: a flax path ``a/layers_3/b/kernel`` reads torch key ``a.layers.3.b.weight``
(``_<n>`` → ``.<n>``; ``scale``/``embedding`` → ``weight``; frozen-BN ``mean``/``var`` →
``running_mean``/``running_var``; ``q_proj``/``k_proj``/``v_proj`` → thirds of ``in_proj_*``).
Conv kernels go ``[O, I, kh, kw]`` → ``[kh, kw, I, O]``, linear ``[O, I]`` → ``[I, O]``.
Architecture sizes (depth, width, d_model, layer counts, FFN size, pre-norm) are read from the
checkpoint; heads whose shape differs from the target (class count, query count) and heads the
checkpoint lacks (rotation, translation) are re-initialised and listed. Any other missing,
unexpected or mis-shaped key raises :class:`ConversionError` naming it.

Output (:func:`save_variables`): a directory with ``variables.msgpack`` (``flax.serialization``
msgpack of ``{"params", "batch_stats"}`` as numpy float32) and ``model.json`` (``model``: the class
name, ``kwargs``: its constructor arguments, ``source``, ``layout``, ``reinitialised``).
:func:`load_variables` reads it back. Torch is needed only here (the ``convert`` extra); loading
uses ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import re
from collections.abc import Collection, Mapping, Sequence
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np

from transpose_jax.atomic import write_atomic
from transpose_jax.models.detector import ROTATION_SIZES, TRANSLATIONS, TransPose
from transpose_jax.models.resnet import SPECS, ResNet

log = logging.getLogger("transpose_jax.convert")

VARIABLES_FILE = "variables.msgpack"
META_FILE = "model.json"
DETR_BACKBONE = "backbone.0.body."
# flax top-level modules that may be re-initialised when absent from or mis-shaped in a checkpoint
TRANSPOSE_HEADS = (
    "class_embed",
    "query_embed",
    "bbox_embed",
    "rotation_embed",
    "translation_embed",
)
TORCHVISION_IGNORED = (r"^fc\.", r"num_batches_tracked$")
#: bin/convert-weights' flags that only a DETR checkpoint takes.
DETR_FLAGS = ("num_classes", "num_queries", "num_heads", "dropout", "rotation", "translation",
              "seed")  # fmt: skip
_BN_LEAVES = {"mean": "running_mean", "var": "running_var", "scale": "weight", "bias": "bias"}
_PARAM_LEAVES = {"kernel": "weight", "bias": "bias", "scale": "weight", "embedding": "weight"}
_QKV = ("q_proj", "k_proj", "v_proj")


class ConversionError(ValueError):
    """A checkpoint that cannot be converted; the message names the key, shape or file."""


def load_torch_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read a ``.pth`` with ``torch.load(weights_only=True)``; unwrap DETR's ``{"model": ...}``.

    Returns:
      torch key → numpy array: floating tensors as float32 (a ``bfloat16`` or ``float16``
      checkpoint is widened, numpy has no ``bfloat16``), others in their own dtype
      (``num_batches_tracked``: int64).
    Raises:
      ConversionError: missing file, a pickle that is not plain tensors, or no state dict inside.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        raise ConversionError(f"{path}: a folder; give the checkpoint file (.pth) itself")
    if not path.is_file():
        raise ConversionError(f"checkpoint not found: {path}")
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ConversionError(
            "convert needs torch (CPU build: pip install torch --index-url "
            "https://download.pytorch.org/whl/cpu; or pip install -e '.[convert]' in the clone)"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        # torch's message opens with a paragraph on the weights_only default; the cause follows
        cause = re.search(r"WeightsUnpickler error:\s*(.+?)\s*(?:\n\s*\n|$)", str(e), re.S)
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), "")
        first = f"WeightsUnpickler error: {cause.group(1)}" if cause else first
        hint = (
            "A DETR training checkpoint also pickles 'args' and optimiser state: re-save only "
            "its 'model' entry, torch.save({'model': ckpt['model']}, path)"
            if "Unsupported global" in str(e)
            else "Not a torch checkpoint, or one cut short or damaged: download it again"
        )
        raise ConversionError(
            f"{path}: torch.load(weights_only=True) failed ({type(e).__name__}: {first}). {hint}"
        ) from e
    obj = _unwrap(obj, path)
    out = {}
    for key, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise ConversionError(f"{path}: entry {key!r} is {type(value).__name__}, not a tensor")
        value = value.detach().cpu()
        out[key] = (value.float() if value.is_floating_point() else value).numpy()
    return out


#: Entries a training checkpoint keeps its state dict under (DETR's ``model``; Lightning,
#: timm and mmcv's ``state_dict``; an exponential moving average's ``model_ema`` / ``ema``),
#: in the order taken when several hold one.
STATE_DICT_ENTRIES = ("model", "state_dict", "model_ema", "ema")
#: The prefix ``torch.nn.parallel.DistributedDataParallel`` (and ``DataParallel``) puts on every
#: key of the model it wraps.
DDP_PREFIX = "module."

#: Key prefixes of a Hugging Face ``DetrForObjectDetection`` state dict.
HF_DETR_KEYS = ("model.backbone.conv_encoder.", "class_labels_classifier.", "bbox_predictor.")


def _unwrap(obj: Any, path: pathlib.Path) -> dict[str, Any]:
    """The state dict inside a loaded checkpoint: ``obj`` itself, or the first mapping of
    :data:`STATE_DICT_ENTRIES` when ``obj`` holds no tensors at its top level; a
    :data:`DDP_PREFIX` on every key is dropped (said in the log)."""
    if not isinstance(obj, Mapping):
        raise ConversionError(f"{path}: expected a state dict, got {type(obj).__name__}")
    nested = [k for k in STATE_DICT_ENTRIES if isinstance(obj.get(k), Mapping)]
    if nested and not any(hasattr(v, "shape") for v in obj.values()):
        log.info("%s: the state dict under its entry %r", path, nested[0])
        obj = obj[nested[0]]
    if obj and all(isinstance(k, str) and k.startswith(DDP_PREFIX) for k in obj):
        log.info("%s: every key starts with %r (a DistributedDataParallel model): dropped",
                 path, DDP_PREFIX)  # fmt: skip
        obj = {k[len(DDP_PREFIX) :]: v for k, v in obj.items()}
    return dict(obj)


def detect_layout(state_dict: Mapping[str, Any]) -> str:
    """``"detr"`` (keys under ``backbone.0.body.`` and ``transformer.``) or ``"torchvision"``."""
    if any(k.startswith(DETR_BACKBONE) for k in state_dict):
        return "detr"
    if "conv1.weight" in state_dict:
        return "torchvision"
    hugging_face = any(k.startswith(HF_DETR_KEYS) for k in state_dict)
    hint = (
        "; this is a Hugging Face transformers DetrForObjectDetection checkpoint, whose names "
        "are not read: take the original facebookresearch/detr .pth of the same model"
        if hugging_face
        else ""
    )
    raise ConversionError(
        "cannot tell the checkpoint layout: no 'conv1.weight' (torchvision ResNet) and no "
        f"'{DETR_BACKBONE}*' keys (DETR); first keys: {sorted(state_dict)[:5]}{hint}"
    )


def infer_resnet(state_dict: Mapping[str, Any], prefix: str = "") -> dict[str, int]:
    """``dict(depth, width)`` of a torchvision-layout ResNet from its block counts and stem size."""
    stem = prefix + "conv1.weight"
    if stem not in state_dict:
        raise ConversionError(f"missing key {stem!r}: not a ResNet state dict")
    counts = []
    for stage in range(1, 5):
        pattern = re.compile(rf"^{re.escape(prefix)}layer{stage}\.(\d+)\.")
        blocks = {int(m.group(1)) for k in state_dict if (m := pattern.match(k))}
        counts.append(len(blocks))
    kind = "bottleneck" if f"{prefix}layer1.0.conv3.weight" in state_dict else "basic"
    for depth, spec in SPECS.items():
        if spec == (kind, tuple(counts)):
            return dict(depth=depth, width=int(state_dict[stem].shape[0]))
    raise ConversionError(
        f"ResNet with {kind} blocks {counts} per stage (keys {prefix}layer1..4) matches none of "
        f"depths {sorted(SPECS)}"
    )


def infer_detr(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """TransPose sizes read from a DETR state dict: backbone depth/width, d_model, layer counts,
    ffn_dim, pre_norm."""
    for key in ("input_proj.weight", "transformer.encoder.layers.0.linear1.weight"):
        if key not in state_dict:
            raise ConversionError(f"DETR checkpoint: missing key {key!r}")
    resnet = infer_resnet(state_dict, DETR_BACKBONE)

    def count(part: str) -> int:
        pattern = re.compile(rf"^transformer\.{part}\.layers\.(\d+)\.")
        return len({int(m.group(1)) for k in state_dict if (m := pattern.match(k))})

    return dict(
        backbone_depth=resnet["depth"],
        backbone_width=resnet["width"],
        d_model=int(state_dict["input_proj.weight"].shape[0]),
        num_encoder_layers=count("encoder"),
        num_decoder_layers=count("decoder"),
        ffn_dim=int(state_dict["transformer.encoder.layers.0.linear1.weight"].shape[0]),
        pre_norm="transformer.encoder.norm.weight" in state_dict,
    )


def torch_key(
    path: Sequence[str], prefixes: Mapping[str, str] | None = None
) -> tuple[str, int | None]:
    """Torch key and ``in_proj`` third (0, 1, 2 or None) of a flax path ``(collection, ..., leaf)``.

    ``prefixes`` maps a flax top-level module to its torch prefix, e.g.
    ``{"backbone": "backbone.0.body."}``.
    """
    collection, *modules, leaf = path
    chunk = None
    if modules and modules[-1] in _QKV:
        chunk = _QKV.index(modules[-1])
        modules, leaf = modules[:-1], f"in_proj_{'weight' if leaf == 'kernel' else leaf}"
    else:
        leaf = (_BN_LEAVES if collection == "batch_stats" else _PARAM_LEAVES)[leaf]
    head, prefixes = "", prefixes or {}
    if modules and modules[0] in prefixes:
        head, modules = prefixes[modules[0]], modules[1:]
    return head + ".".join([re.sub(r"_(\d+)$", r".\1", m) for m in modules] + [leaf]), chunk


def _to_flax(value: np.ndarray, leaf: str, target_ndim: int, chunk: int | None) -> np.ndarray:
    """Re-lay a torch tensor for flax: kernels transposed, ``in_proj`` sliced."""
    if chunk is not None:
        value = np.split(value, 3, axis=0)[chunk]
    if leaf == "kernel":
        if value.ndim == 4 and target_ndim == 4:  # conv [O, I, kh, kw] -> [kh, kw, I, O]
            value = value.transpose(2, 3, 1, 0)
        elif value.ndim == 4 and target_ndim == 2 and value.shape[2:] == (1, 1):  # 1x1 conv
            value = value[:, :, 0, 0].T
        elif value.ndim == 2:  # linear [O, I] -> [I, O]
            value = value.T
    return np.ascontiguousarray(value, dtype=np.float32)


def convert_state_dict(
    state_dict: Mapping[str, np.ndarray],
    reference: Mapping[str, Any],
    *,
    prefixes: Mapping[str, str] | None = None,
    reinit: Collection[str] = (),
    ignore: Sequence[str] = (),
) -> tuple[dict[str, Any], list[str]]:
    """Fill flax variables shaped like ``reference`` from a torch state dict, by name.

    Args:
      state_dict: torch key → numpy array.
      reference: initialised flax variables of the target (``{"params", "batch_stats"}``); their
        shapes are the target's and their values are kept for re-initialised leaves.
      prefixes: flax top-level module → torch key prefix (see :func:`torch_key`).
      reinit: flax top-level module names that may be re-initialised when their torch key is
        missing or has another shape.
      ignore: regexes of torch keys to drop silently.
    Returns:
      ``(variables, reinitialised)``: nested dicts of float32 numpy arrays, and the ``/``-joined
      flax paths that kept their initial value.
    Raises:
      ConversionError: a missing, unexpected or mis-shaped key outside ``reinit``, naming both
        the torch key and the flax path; NaN or inf values in a tensor that is used, naming
        the keys (how many, the first five).
    """
    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(reference))
    out, reinitialised, used, missing = {}, [], set(), []
    nonfinite: dict[str, str] = {}
    for path, ref in flat.items():
        name = "/".join(path)
        key, chunk = torch_key(path, prefixes)
        top = path[1]
        value = None
        if key in state_dict:
            used.add(key)
            value = _to_flax(state_dict[key], path[-1], len(ref.shape), chunk)
        if value is not None and value.shape == tuple(ref.shape):
            out[path] = value
            if path[-1] == "var" and (value < 0).any():  # rsqrt(var + eps): NaN features
                raise ConversionError(
                    f"key {key!r}: {int((value < 0).sum())} negative batch-norm running "
                    "variances: the file is damaged; convert a good copy"
                )
            if key not in nonfinite and not np.isfinite(value).all():
                raw = np.asarray(state_dict[key])
                bad = raw.size - np.count_nonzero(np.isfinite(raw))
                nonfinite[key] = f"{key!r} ({bad} of {raw.size} values)"
        elif top in reinit:
            out[path] = np.asarray(ref, np.float32)
            reinitialised.append(name)
        elif value is None:
            missing.append(f"{key!r} (for {name})")
        else:
            raise ConversionError(
                f"key {key!r}: shape {state_dict[key].shape} gives {value.shape} for {name}, "
                f"which needs {tuple(ref.shape)}"
            )
    fresh = set(reinitialised)
    loaded_heads = {path[1] for path in out if "/".join(path) not in fresh}
    for head in sorted({name.split("/")[1] for name in reinitialised} & loaded_heads):
        keys = [repr(torch_key(tuple(n.split("/")), prefixes)[0]) for n in reinitialised
                if n.split("/")[1] == head]  # fmt: skip
        raise ConversionError(  # a head of other sizes is re-initialised whole, never in part
            f"checkpoint holds {head} only in part: {', '.join(keys[:5])} missing or mis-shaped "
            "while the rest of it is there: a damaged or edited file; convert a complete one"
        )
    if missing:
        raise ConversionError(
            f"checkpoint is missing {len(missing)} key(s): {', '.join(missing[:8])}"
            + (" ..." if len(missing) > 8 else "")
        )
    unexpected = sorted(
        k for k in state_dict if k not in used and not any(re.search(p, k) for p in ignore)
    )
    if unexpected:
        raise ConversionError(
            f"checkpoint has {len(unexpected)} unexpected key(s) the target model does not use: "
            f"{', '.join(map(repr, unexpected[:8]))}" + (" ..." if len(unexpected) > 8 else "")
        )
    if nonfinite:
        listed = list(nonfinite.values())
        raise ConversionError(
            f"checkpoint has NaN or inf values in {len(listed)} key(s): {', '.join(listed[:5])}"
            + (" ..." if len(listed) > 5 else "")
            + "; the file is damaged or was saved from a diverged training: convert a good copy"
        )
    return flax.traverse_util.unflatten_dict(out), reinitialised


def _init(model: Any, seed: int | None, **kwargs: Any) -> dict[str, Any]:
    """Initial variables of ``model`` from a 32×32 dummy image (parameters do not depend on it);
    ``seed=None`` gives only their shapes. Uses the rbg PRNG: on CPU its init compiles 2–3× faster
    than threefry's."""
    image = jnp.zeros((1, 32, 32, 3), jnp.float32)

    def init(rng: jax.Array) -> Any:
        return model.init(rng, image, **kwargs)

    if seed is None:
        return jax.eval_shape(init, jax.random.key(0, impl="rbg"))
    return jax.device_get(jax.jit(init)(jax.random.key(seed, impl="rbg")))


def convert_torchvision_resnet(
    state_dict: Mapping[str, np.ndarray], *, dilation: bool = False
) -> tuple[dict[str, Any], dict[str, Any]]:
    """torchvision ResNet state dict → ``(ResNet variables, ResNet kwargs)`` (``fc`` dropped)."""
    kwargs = dict(**infer_resnet(state_dict), dilation=dilation)
    reference = _init(ResNet(**kwargs), None)
    variables, _ = convert_state_dict(state_dict, reference, ignore=TORCHVISION_IGNORED)
    return variables, kwargs


def convert_detr(
    state_dict: Mapping[str, np.ndarray],
    *,
    num_classes: int = 21,
    num_queries: int = 21,
    num_heads: int = 8,
    dilation: bool = False,
    dropout: float = 0.1,
    rotation: str = "6d",
    translation: str = "xyz",
    seed: int = 0,
) -> tuple[dict[str, Any], dict[str, Any], list[str]]:
    """DETR state dict → ``(TransPose variables, TransPose kwargs, re-initialised paths)``.

    Sizes come from the checkpoint (:func:`infer_detr`); the arguments set what it cannot tell
    (DETR-DC5 has the same keys as DETR, so pass ``dilation=True`` for it). Heads
    (``TRANSPOSE_HEADS``) that are missing or mis-shaped keep a fresh init from ``seed``.

    Raises:
      ConversionError: ``num_classes``, ``num_queries`` or ``num_heads`` below 1, or a
        ``num_heads`` that does not divide the checkpoint's ``d_model``, naming the
        ``bin/convert-weights`` flag.
    """
    for flag, value in (("--num-classes", num_classes), ("--num-queries", num_queries),
                        ("--num-heads", num_heads)):  # fmt: skip
        if value < 1:
            raise ConversionError(f"{flag} {value}: must be >= 1")
    kwargs = dict(
        num_classes=num_classes, num_queries=num_queries, num_heads=num_heads,
        dilation=dilation, dropout=dropout, rotation=rotation, translation=translation,
        **infer_detr(state_dict),
    )  # fmt: skip
    if kwargs["d_model"] % num_heads:
        raise ConversionError(
            f"--num-heads {num_heads}: the checkpoint's d_model={kwargs['d_model']} "
            "(input_proj.weight) is not divisible by it; DETR's checkpoints use 8"
        )
    extra = dict(K=jnp.eye(3)[None]) if translation == "centre_depth" else {}
    reference = _init(TransPose(**kwargs), seed, **extra)
    variables, reinitialised = convert_state_dict(
        state_dict,
        reference,
        prefixes={"backbone": DETR_BACKBONE},
        reinit=TRANSPOSE_HEADS,
        ignore=TORCHVISION_IGNORED[1:],
    )
    return variables, kwargs, reinitialised


def save_variables(out_dir: str | pathlib.Path, variables: Any, meta: Mapping[str, Any]) -> None:
    """Write ``variables.msgpack`` and ``model.json`` (``meta``) into ``out_dir`` (created).

    Each file is written to a temporary name and renamed, so an interrupted conversion leaves no
    truncated file behind."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = jax.tree.map(np.asarray, flax.core.unfreeze(variables))
    write_atomic(out_dir / VARIABLES_FILE, flax.serialization.msgpack_serialize(state))
    text = json.dumps(dict(meta), indent=2, sort_keys=True) + "\n"
    write_atomic(out_dir / META_FILE, text.encode())


def load_variables(out_dir: str | pathlib.Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read what :func:`save_variables` wrote: ``(variables, meta)``.

    ``meta["model"]`` is ``"TransPose"`` or ``"ResNet"``, ``meta["kwargs"]`` its constructor
    arguments: ``TransPose(**meta["kwargs"]).apply(variables, image)``.

    Raises:
      FileNotFoundError: ``variables.msgpack`` or ``model.json`` is not in ``out_dir``.
      ConversionError: either file cannot be read or holds something else (truncated, not
        written by ``bin/convert-weights``), naming the file.
    """
    out_dir = pathlib.Path(out_dir)
    for name in (VARIABLES_FILE, META_FILE):
        if not (out_dir / name).is_file():
            raise FileNotFoundError(f"converted weights: {out_dir / name} not found")
    again = "convert the weights again (bin/convert-weights)"
    path = out_dir / VARIABLES_FILE
    try:
        variables = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # msgpack raises its own types (ExtraData, FormatError, ValueError)
        raise ConversionError(
            f"{path}: not a readable flax msgpack ({type(e).__name__}: {e}); {again}"
        ) from None
    if not isinstance(variables, Mapping) or not isinstance(variables.get("params"), Mapping):
        raise ConversionError(f"{path}: holds no 'params' collection of variables; {again}")
    path = out_dir / META_FILE
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConversionError(f"{path}: not valid JSON ({e}); {again}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("kwargs", {}), Mapping):
        raise ConversionError(
            f"{path}: expected an object with 'model' and 'kwargs' (an object), got "
            f"{json.dumps(meta)[:80]}; {again}"
        )
    return dict(variables), meta


def _positive_int(text: str) -> int:
    """argparse type of a count flag: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def _dropout(text: str) -> float:
    """argparse type of ``--dropout``: a probability in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1), got {text!r}")
    return value


def _seed(text: str) -> int:
    """argparse type of ``--seed``: an integer in [0, 2**63), as ``config.train.seed``."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63), got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``bin/convert-weights`` command line."""
    p = argparse.ArgumentParser(
        prog="bin/convert-weights",
        description=(
            "Convert a torchvision ResNet state dict or an official DETR checkpoint (.pth) into "
            f"Flax variables: OUTPUT/{VARIABLES_FILE} (flax msgpack of params + batch_stats) and "
            f"OUTPUT/{META_FILE} (model class, constructor kwargs, re-initialised heads). "
            "Architecture sizes are read from the checkpoint."
        ),
    )
    p.add_argument("input", type=pathlib.Path, help="the .pth file (torch.load weights_only)")
    p.add_argument("output", type=pathlib.Path, help="output directory (created)")
    p.add_argument(
        "--layout", choices=("auto", "torchvision", "detr"), default="auto",
        help="checkpoint layout; auto tells them apart by key names (default: auto)",
    )  # fmt: skip
    p.add_argument(
        "--num-classes", type=_positive_int, default=21,
        help="DETR: object classes C of the target (logits C+1); the class head is "
        "re-initialised when it differs from the checkpoint's (default: 21, YCB-V)",
    )  # fmt: skip
    p.add_argument(
        "--num-queries", type=_positive_int, default=21,
        help="DETR: object queries of the target; re-initialised when it differs (default: 21)",
    )  # fmt: skip
    p.add_argument(
        "--num-heads", type=_positive_int, default=8,
        help="DETR: attention heads (not stored in the checkpoint; default: 8)",
    )  # fmt: skip
    p.add_argument(
        "--dilation", action="store_true",
        help="DC5 checkpoint / dilated last stage (not stored in the checkpoint)",
    )  # fmt: skip
    p.add_argument("--dropout", type=_dropout, default=0.1, help="DETR: dropout (default: 0.1)")
    p.add_argument(
        "--rotation", choices=sorted(ROTATION_SIZES), default="6d",
        help="DETR: rotation head of the target, freshly initialised (default: 6d)",
    )  # fmt: skip
    p.add_argument(
        "--translation", choices=TRANSLATIONS, default="xyz",
        help="DETR: translation head of the target, freshly initialised (default: xyz)",
    )  # fmt: skip
    p.add_argument(
        "--seed", type=_seed, default=0, help="seed of re-initialised heads (default: 0)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.add_argument(
        "--verbosity", choices=("debug", "info", "warning", "error"), default="info",
        help="log level (default: info)",
    )  # fmt: skip
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (``bin/convert-weights``, ``transpose-convert-weights``).

    A checkpoint that cannot be converted (missing, unreadable, foreign keys or shapes, NaN or
    inf values) or an output that cannot be written exits with status 2 and one line naming the
    file, as argparse does for a bad flag."""
    from transpose_jax.logs import setup_logging

    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbosity)
    blocker = next((p for p in (args.output, *args.output.parents) if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        parser.error(f"{args.output}: {blocker} is a file; the output is a folder (it gets "
                     f"{VARIABLES_FILE} and {META_FILE})")  # fmt: skip
    if not args.overwrite and (args.output / VARIABLES_FILE).exists():
        parser.error(f"{args.output / VARIABLES_FILE} exists; pass --overwrite to replace it")
    if "dc5" in args.input.name.lower() and not args.dilation:
        log.warning("%s: the name says DC5 (a dilated last stage), and --dilation is not "
                    "given: its backbone would run undilated", args.input)  # fmt: skip
    detr_only = [f"--{k.replace('_', '-')}" for k in DETR_FLAGS
                 if getattr(args, k) != parser.get_default(k)]  # fmt: skip
    try:
        return _convert(args, detr_only)
    except (ConversionError, OSError) as e:
        message = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
        if str(args.input) not in message and str(args.output) not in message:
            message = f"{args.input}: {message}"
        parser.error(message)


def _convert(args: argparse.Namespace, detr_only: Sequence[str] = ()) -> int:
    """:func:`main` once the flags are parsed; ``detr_only``: the :data:`DETR_FLAGS` given other
    than their defaults, refused for a torchvision ResNet, which takes none of them."""
    state_dict = load_torch_state_dict(args.input)
    layout = detect_layout(state_dict) if args.layout == "auto" else args.layout
    if layout == "torchvision" and detr_only:
        raise ConversionError(
            f"{', '.join(detr_only)}: options of a DETR conversion; this is a torchvision ResNet "
            "checkpoint, converted as a backbone alone (the heads and their sizes come from the "
            "config that loads it)"
        )
    if layout == "torchvision":
        variables, kwargs = convert_torchvision_resnet(state_dict, dilation=args.dilation)
        model, reinitialised = "ResNet", []
    else:
        model = "TransPose"
        variables, kwargs, reinitialised = convert_detr(
            state_dict, num_classes=args.num_classes, num_queries=args.num_queries,
            num_heads=args.num_heads, dilation=args.dilation, dropout=args.dropout,
            rotation=args.rotation, translation=args.translation, seed=args.seed,
        )  # fmt: skip
    meta = dict(
        model=model, kwargs=kwargs, source=str(args.input), layout=layout,
        reinitialised=reinitialised,
    )  # fmt: skip
    save_variables(args.output, variables, meta)
    count = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(variables["params"]))
    log.info("%s (%s, %d params) -> %s", args.input, layout, count, args.output)
    for head in sorted({name.split("/")[1] for name in reinitialised}):
        log.info("re-initialised (missing from or mis-shaped in the checkpoint): %s", head)
    return 0
