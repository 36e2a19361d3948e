"""The detection and regression transformer of TransPose (arXiv 2307.05561, Sec. III-A, Fig. 2).

ResNet backbone → 1×1 input projection of C5 to ``d_model`` → sine position encoding → DETR
encoder–decoder over ``num_queries`` learned queries → per-query FFN heads, applied to every decoder
layer (the last gives the prediction, the others the auxiliary outputs):

- ``class_embed``: linear, ``C + 1`` logits (index C = "no object");
- ``bbox_embed``: 3-layer MLP, sigmoid → the 2D patch as normalised ``(cx, cy, w, h)`` of the
  unpadded image (``boxes.to_patch`` gives the paper's ψ);
- ``rotation_embed``: 3-layer MLP → ``"6d"`` (Zhou et al. 2019; the paper's choice) through
  :func:`geometry.rot6d_to_matrix`, or ``"quaternion"`` through
  :func:`geometry.quaternion_to_matrix`; the output is always ``R [..., 3, 3]``. The last bias
  is the identity rotation; the kernel's initial output moves the start off it (30–47° on
  three seeds at d_model 256). With ``rotation_input="roi"`` (an option; the paper's head
  reads the query alone) its input is the query's output concatenated with
  :class:`RoIRotationFeatures` of the query's box. With ``rotation_frame="allocentric"`` (an
  option) the head's rotation is read relative to the ray through the box centre and turned into
  the camera frame (:func:`geometry.allocentric_to_egocentric`; needs ``K``). With
  ``rotation_per_class=True`` (an option; the paper's head is shared) the MLP's last dense layer
  gives one rotation per class in every decoder layer (PoseCNN's and Mask R-CNN's class-specific
  heads): ``R`` is the one of the query's predicted class (argmax over the C object logits),
  ``R_classes`` all of them, and the loss reads the one of the matched target's class;
- ``translation_embed``: 3-layer MLP → ``t`` in metres (the paper's t2, eq. 14 fuses it with the
  depth-based t1). ``"xyz"`` (default) regresses ``t`` directly, K-free; the last bias starts at
  ``(0, 0, 1)``, 1 m in front of the camera, which the kernel's initial output moves by up to a
  metre or so. ``"centre_depth"`` predicts
  the projected centre ``(u, v) = sigmoid(·) · (W, H)`` of the unpadded image (the box convention)
  and ``z = exp(·)`` (clipped to ``e^±6`` m), then back-projects with the image's intrinsics:
  it needs ``K [B, 3, 3]`` of the network input passed to ``__call__``, and the unpadded size,
  which it reads from ``mask``.

Queries (``query_selection``):

- ``"learned"`` (default; DETR and the paper): ``num_queries`` learned embeddings, initialised
  N(0, 1) as DETR's, are the query positions, the decoder input starts at 0;
- ``"encoder"`` (two-stage selection of Deformable DETR / Efficient DETR, for training from
  scratch on small data): every encoder token proposes a class (``enc_class_embed``) and a box,
  ``sigmoid(enc_bbox_embed(f) + logit(anchor))`` around its cell's anchor (:func:`token_anchors`),
  from ``f = LayerNorm(enc_output(memory))``. The ``num_queries`` highest-scoring real tokens,
  local maxima of the score first (:func:`_peaks_first`, so the queries spread over distinct
  objects), become the queries: their features ``f`` the decoder input, their proposed boxes
  (gradient stopped) the reference boxes whose sine encoding
  (:func:`~transpose_jax.models.position.box_sine_encoding`) through ``query_pos_embed`` gives the
  query positions, and every layer's box is ``sigmoid(bbox_embed(h) + logit(reference))``. The
  proposals are returned as ``enc`` and trained by their own matching
  (:func:`transpose_jax.losses.detection_loss`). It needs ``num_queries`` ≤ the feature tokens.

Parameter names mirror DETR's (``backbone``, ``input_proj``, ``query_embed``, ``transformer``,
``class_embed``, ``bbox_embed/layers_{i}``), so :mod:`transpose_jax.convert` loads a DETR checkpoint
by name and re-initialises only the heads whose shapes differ and the pose heads.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from transpose_jax import geometry
from transpose_jax.models import matmul
from transpose_jax.models.position import box_sine_encoding, sine_position_encoding
from transpose_jax.models.resnet import (
    ResNet,
    check_image,
    feature_channels,
    feature_mask,
    output_stride,
)
from transpose_jax.models.roi import roi_align, unpadded_size
from transpose_jax.models.transformer import Transformer

ROTATION_SIZES = {"6d": 6, "quaternion": 4}
TRANSLATIONS = ("xyz", "centre_depth")
QUERY_SELECTIONS = ("learned", "encoder")
ROTATION_INPUTS = ("query", "roi")
#: ``rotation_frame``: what the rotation head regresses (module doc).
ROTATION_FRAMES = ("camera", "allocentric")
#: The backbone maps ``rotation_input="roi"`` may read (name -> stride).
ROI_LEVELS = {"C1": 2, "C2": 4, "C3": 8}
DTYPES = ("float32", "bfloat16")  # the compute dtype; parameters and outputs stay float32
#: Side of a token's anchor box in feature cells (``query_selection="encoder"``).
ANCHOR_CELLS = 2.0
_LOGIT_EPS = 1e-4
_RULED_OUT_LOGIT = -30.0
_IDENTITY = {"6d": (1.0, 0.0, 0.0, 0.0, 1.0, 0.0), "quaternion": (1.0, 0.0, 0.0, 0.0)}
_T_BIAS = {"xyz": (0.0, 0.0, 1.0), "centre_depth": (0.0, 0.0, 0.0)}
_LOG_DEPTH_CLIP = 6.0
#: The smallest value of each integer size attribute (``check_settings``); 0 encoder layers
#: leave the memory the projected features.
_INT_MINIMA = {
    "num_classes": 1, "num_queries": 1, "backbone_width": 1, "d_model": 2, "num_heads": 1,
    "num_encoder_layers": 0, "num_decoder_layers": 1, "ffn_dim": 1,
}  # fmt: skip


class MLP(nn.Module):
    """``num_layers`` dense layers (``layers_{i}``), ReLU between; DETR's ``MLP``.

    ``last_bias``, if given, initialises the last layer's bias (``[output_dim]``).
    """

    hidden_dim: int
    output_dim: int
    num_layers: int = 3
    last_bias: Sequence[float] | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """``x [..., d]`` → ``[..., output_dim]``."""
        for i in range(self.num_layers):
            last = i == self.num_layers - 1
            bias_init = nn.initializers.zeros
            if last and self.last_bias is not None:
                bias_init = nn.initializers.constant(np.asarray(self.last_bias, np.float32))
            features = self.output_dim if last else self.hidden_dim
            x = nn.Dense(features, dtype=self.dtype, bias_init=bias_init, name=f"layers_{i}")(x)
            if not last:
                x = nn.relu(x)
        return x


class TransPose(nn.Module):
    """Detection and regression transformer; construct as ``TransPose(**config.model)``.

    Attributes:
      num_classes: object classes C (logits have C + 1).
      num_queries: learned object queries N_c (21 in the paper, one per YCB-V class).
      backbone_depth, backbone_width, dilation: the :class:`~transpose_jax.models.resnet.ResNet`.
      d_model, num_heads, num_encoder_layers, num_decoder_layers, ffn_dim, dropout, pre_norm: the
        :class:`~transpose_jax.models.transformer.Transformer` (DETR defaults).
      query_selection: ``"learned"`` (DETR, the paper) or ``"encoder"`` (queries chosen from the
        encoder's token proposals, see the module doc).
      rotation: ``"6d"`` or ``"quaternion"`` head parametrisation.
      rotation_input: ``"query"`` (the paper: the rotation FFN reads the decoder output) or
        ``"roi"`` (it also reads :class:`RoIRotationFeatures` of the query's box, so it sees the
        object at the backbone's resolution rather than through a query vector).
      roi_level: the backbone map ``"roi"`` samples: ``"C3"`` (stride 8, default), ``"C2"``
        (stride 4: twice the detail on small objects, fewer channels) or ``"C1"`` (stride 2, the
        stem convolution's output: the image's detail after one 7×7 convolution; pair it with a
        larger ``roi_size``, whose samples would otherwise skip cells).
      roi_size, roi_width, roi_blocks: the ``"roi"`` head's grid side S, its first convolutions'
        width (0: the sampled map's channels) and its number of blocks (each a 3×3 convolution
        and a strided one, the width doubling from block to block); see
        :class:`RoIRotationFeatures`.
      roi_coords: the ``"roi"`` head also predicts, at each of its S × S samples, the model
        coordinates of the surface seen there (output ``coords``, trained by the ``coords`` loss
        term) and passes them on to the rotation — dense correspondences as in CDPN / GDR-Net.
      rotation_per_class: one rotation output per class (module doc; the paper: False).
      rotation_frame: ``"camera"`` (the paper: the head regresses ``R`` itself) or
        ``"allocentric"`` (it regresses the rotation relative to the viewing ray through its box
        centre, which is what the patch shows, 3D-RCNN / GDR-Net; ``R = ray_rotation(ray) · R_allo``
        with the box gradient-stopped; needs ``K``).
      translation: ``"xyz"`` (K-free) or ``"centre_depth"`` (needs ``K``, see the module doc).
      dtype: compute dtype (``"float32"``/``"bfloat16"``); parameters and outputs stay float32.
    """

    num_classes: int = 21
    num_queries: int = 21
    backbone_depth: int = 101
    backbone_width: int = 64
    dilation: bool = False
    d_model: int = 256
    num_heads: int = 8
    num_encoder_layers: int = 6
    num_decoder_layers: int = 6
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    query_selection: str = "learned"
    rotation: str = "6d"
    rotation_input: str = "query"
    roi_level: str = "C3"
    roi_size: int = 8
    roi_width: int = 0
    roi_blocks: int = 1
    roi_coords: bool = False
    rotation_frame: str = "camera"
    rotation_per_class: bool = False
    translation: str = "xyz"
    dtype: str = "float32"

    def check_settings(self) -> None:
        """Check the attributes alone (no input needed): ``config.check_values`` calls it when a
        config loads, so a bad ``config.model`` value fails before any data is read.

        Raises:
          ValueError: naming the attribute, its value and what it must be.
        """
        feature_channels(self.backbone_depth)  # 18, 34, 50 or 101
        for name, low in _INT_MINIMA.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"TransPose.{name}={value!r}: must be an int >= {low}")
        # flax's Dropout zeroes everything at a rate >= 1 and scales by 1/(1 - rate) below 0
        if not 0 <= self.dropout < 1:  # NaN fails too
            raise ValueError(f"TransPose.dropout={self.dropout!r}: must be a probability in [0, 1)")
        if self.rotation not in ROTATION_SIZES:
            raise ValueError(
                f"TransPose.rotation={self.rotation!r}: choose one of {sorted(ROTATION_SIZES)}"
            )
        if self.rotation_input not in ROTATION_INPUTS:
            raise ValueError(
                f"TransPose.rotation_input={self.rotation_input!r}: choose one of "
                f"{list(ROTATION_INPUTS)}"
            )
        if self.roi_level not in ROI_LEVELS:
            raise ValueError(
                f"TransPose.roi_level={self.roi_level!r}: choose one of {list(ROI_LEVELS)}"
            )
        if self.roi_blocks < 1 or self.roi_width < 0:
            raise ValueError(
                f"TransPose.roi_blocks={self.roi_blocks}, roi_width={self.roi_width}: the RoI "
                "head needs at least one block and a width >= 0 (0: the map's channels)"
            )
        if self.roi_size < 2**self.roi_blocks or self.roi_size % 2**self.roi_blocks:
            raise ValueError(
                f"TransPose.roi_size={self.roi_size}: each of roi_blocks={self.roi_blocks} "
                f"halves the grid, so it must be a multiple of {2**self.roi_blocks}"
            )
        if self.roi_coords and self.rotation_input != "roi":
            raise ValueError(
                "TransPose.roi_coords=True: the coordinates come from the RoI head; set "
                "rotation_input='roi' too"
            )
        if self.translation not in TRANSLATIONS:
            raise ValueError(
                f"TransPose.translation={self.translation!r}: choose one of {list(TRANSLATIONS)}"
            )
        if self.query_selection not in QUERY_SELECTIONS:
            raise ValueError(
                f"TransPose.query_selection={self.query_selection!r}: choose one of "
                f"{list(QUERY_SELECTIONS)}"
            )
        if self.query_selection == "encoder" and self.d_model % 8:
            raise ValueError(
                f"TransPose.d_model={self.d_model}: query_selection='encoder' needs a multiple "
                "of 8 (the four box coordinates' sine encodings)"
            )
        if self.d_model % 2 or self.d_model % self.num_heads:
            raise ValueError(
                f"TransPose.d_model={self.d_model} must be even and divisible by "
                f"num_heads={self.num_heads}"
            )
        if self.dtype not in DTYPES:
            raise ValueError(f"TransPose.dtype={self.dtype!r}: choose one of {list(DTYPES)}")
        if self.rotation_frame not in ROTATION_FRAMES:
            raise ValueError(
                f"TransPose.rotation_frame={self.rotation_frame!r}: choose one of "
                f"{list(ROTATION_FRAMES)}"
            )

    def _check(self, image: Any, mask: Any, K: Any) -> None:
        self.check_settings()
        check_image(image, mask, output_stride(self.dilation), "TransPose")
        for option, value, needs_k in (
            ("translation", self.translation, "centre_depth"),
            ("rotation_frame", self.rotation_frame, "allocentric"),
        ):
            if value != needs_k:
                continue
            if K is None:
                raise ValueError(f'TransPose({option}="{needs_k}") needs K [B, 3, 3]')
            if tuple(K.shape) != (image.shape[0], 3, 3):
                raise ValueError(
                    f"TransPose: K must be [B, 3, 3] = {(image.shape[0], 3, 3)}, got {K.shape}"
                )

    @nn.compact
    def __call__(
        self,
        image: jax.Array,
        mask: jax.Array | None = None,
        *,
        train: bool = False,
        K: jax.Array | None = None,
    ) -> dict[str, Any]:
        """Predict classes, patches and poses for every query.

        Args:
          image: ``float32[B, H, W, 3]`` ImageNet-normalised, H and W ≥ 32 (16 with dilation).
          mask: ``bool[B, H, W]``, True on real pixels (padding at the bottom/right); None = all.
          train: enables dropout (rng ``"dropout"``).
          K: ``[B, 3, 3]`` intrinsics of ``image``; needed only by ``translation="centre_depth"``.
        Returns:
          ``dict(logits [B, Q, C+1], boxes [B, Q, 4] (cx, cy, w, h) in [0, 1], R [B, Q, 3, 3],
          t [B, Q, 3] metres, aux=dict(same keys, each [L−1, B, ...]))``, float32; with
          ``roi_coords`` also ``coords [B, Q, S, S, 3]`` (model coordinates over the class
          radius at the RoI samples, in ``aux`` too); with ``rotation_per_class`` also
          ``R_classes [B, Q, C, 3, 3]`` (every class's rotation, in ``aux`` too; ``R`` is the
          predicted class's); with ``query_selection="encoder"`` also
          ``query_valid bool[B, Q]`` (False for a query on a padded token, whose logits are
          then fixed to "no object") and ``enc=dict(logits [B, T, C+1], boxes [B, T, 4],
          query_valid bool[B, T])``, the proposals of the T feature tokens.
        Raises:
          ValueError: a bad option, image/mask/K shape, or an image smaller than the stride.
        """
        self._check(image, mask, K)
        dt = jnp.dtype(self.dtype)
        if mask is not None:
            mask = jnp.asarray(mask, bool)
        feats = ResNet(
            self.backbone_depth, self.backbone_width, self.dilation, self.dtype, name="backbone"
        )(image, mask)
        src = feats["C5"]
        b, h, w, _ = src.shape
        if mask is None:
            fmask, valid = jnp.ones((b, h, w), bool), None
        else:
            fmask = feature_mask(mask, output_stride(self.dilation))
            valid = fmask.reshape(b, h * w)
        pos = sine_position_encoding(fmask, self.d_model // 2).astype(dt)
        proj = nn.Dense(self.d_model, dtype=dt, dot_general=matmul.dot_general, name="input_proj")
        src = proj(src)
        transformer = Transformer(
            self.d_model, self.num_heads, self.num_encoder_layers, self.num_decoder_layers,
            self.ffn_dim, self.dropout, self.pre_norm, dt, name="transformer",
        )  # fmt: skip
        tokens = (src.reshape(b, h * w, self.d_model), pos.reshape(b, h * w, self.d_model))
        f32 = jnp.float32
        extra: dict[str, Any] = {}
        if self.query_selection == "learned":
            queries = nn.Embed(  # N(0, 1) as torch's nn.Embedding (DETR), not flax's 1/√d
                self.num_queries, self.d_model, embedding_init=nn.initializers.normal(1.0),
                name="query_embed",
            )(jnp.arange(self.num_queries))  # fmt: skip
            hs, _ = transformer(*tokens, queries.astype(dt), valid, train=train)  # [L, B, Q, d]
            box_logits = MLP(self.d_model, 4, 3, dtype=dt, name="bbox_embed")(hs).astype(f32)
        else:
            memory = transformer.encode(*tokens, valid, train=train)
            tgt, query_pos, ref, index, extra["enc"] = self._select_queries(memory, fmask, dt)
            extra["query_valid"] = jnp.take_along_axis(extra["enc"]["query_valid"], index, 1)
            hs = transformer.decode(tgt, memory, tokens[1], query_pos, valid, train=train)
            delta = MLP(self.d_model, 4, 3, dtype=dt, name="bbox_embed")(hs).astype(f32)
            box_logits = delta + _inverse_sigmoid(ref)

        logits = nn.Dense(self.num_classes + 1, dtype=dt, name="class_embed")(hs).astype(f32)
        if "query_valid" in extra:  # a query on a padded token (tiny image in a batch): no object
            no_object = jnp.full(self.num_classes + 1, _RULED_OUT_LOGIT).at[-1].set(0.0)
            logits = jnp.where(extra["query_valid"][None, ..., None], logits, no_object)
        boxes = jax.nn.sigmoid(box_logits)
        rot_in = hs
        extra_out: dict[str, jax.Array] = {}
        if self.rotation_input == "roi":
            roi = RoIRotationFeatures(
                self.d_model,
                ROI_LEVELS[self.roi_level],
                self.roi_size,
                self.roi_width,
                self.roi_blocks,
                self.roi_coords,
                dt,
                name="rotation_roi",
            )(feats[self.roi_level].astype(dt), boxes, unpadded_size(image.shape, mask))
            if self.roi_coords:
                roi, extra_out["coords"] = roi
            rot_in = jnp.concatenate([hs, roi.astype(hs.dtype)], axis=-1)
        heads = self.num_classes if self.rotation_per_class else 1
        size = ROTATION_SIZES[self.rotation]
        rot = MLP(
            self.d_model, heads * size, 3, _IDENTITY[self.rotation] * heads, dt,
            name="rotation_embed",
        )(rot_in).astype(f32)  # fmt: skip
        rot = rot.reshape(*rot.shape[:-1], heads, size)  # [L, B, Q, heads, size]
        if self.rotation == "6d":
            R = geometry.rot6d_to_matrix(rot)
        else:
            R = geometry.quaternion_to_matrix(rot)
        if self.rotation_frame == "allocentric":
            rays = _box_rays(boxes, image, mask, K)[..., None, :]
            R = geometry.allocentric_to_egocentric(R, rays)
        if self.rotation_per_class:
            extra_out["R_classes"] = R
            label = jnp.argmax(jax.lax.stop_gradient(logits[..., : self.num_classes]), axis=-1)
            R = jnp.take_along_axis(R, label[..., None, None, None], axis=-3)
        R = R[..., 0, :, :]
        raw_t = MLP(self.d_model, 3, 3, _T_BIAS[self.translation], dt, name="translation_embed")(
            hs
        ).astype(f32)
        t = raw_t if self.translation == "xyz" else _centre_depth(raw_t, image, mask, K)

        out = dict(logits=logits, boxes=boxes, R=R, t=t)
        out.update({k: v.astype(f32) for k, v in extra_out.items()})
        final = {k: v[-1] for k, v in out.items()}
        final["aux"] = {k: v[:-1] for k, v in out.items()}
        return {**final, **extra}

    def _select_queries(
        self, memory: jax.Array, fmask: jax.Array, dt: Any
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """Token proposals and the top-scoring ones as decoder queries (``"encoder"`` mode).

        ``memory [B, L, d]``, ``fmask bool[B, h, w]`` → ``(tgt [B, Q, d], query_pos [B, Q, d],
        ref [B, Q, 4], index int[B, Q], enc)``; ``index`` is each query's token, ``enc`` =
        ``logits [B, L, C+1]``, ``boxes [B, L, 4]``, ``query_valid bool[B, L]`` of every token's
        proposal. An image with fewer real tokens than queries gets queries on padded tokens
        (ranked last), ruled out through ``query_valid``.
        """
        b, length, _ = memory.shape
        if self.num_queries > length:
            raise ValueError(
                f"TransPose(query_selection='encoder'): num_queries={self.num_queries} exceeds "
                f"the {length} feature tokens of this input; use fewer queries or a larger image"
            )
        f32 = jnp.float32
        feat = nn.LayerNorm(epsilon=1e-5, dtype=dt, name="enc_output_norm")(
            nn.Dense(self.d_model, dtype=dt, name="enc_output")(memory)
        )
        logits = nn.Dense(self.num_classes + 1, dtype=dt, name="enc_class_embed")(feat).astype(f32)
        delta = MLP(self.d_model, 4, 3, dtype=dt, name="enc_bbox_embed")(feat).astype(f32)
        valid = fmask.reshape(b, length)
        boxes = jax.nn.sigmoid(delta + _inverse_sigmoid(token_anchors(fmask)))
        score = jnp.max(jax.nn.softmax(logits, axis=-1)[..., :-1], axis=-1)
        _, index = jax.lax.top_k(_peaks_first(score, fmask), self.num_queries)  # [B, Q]
        ref = jax.lax.stop_gradient(jnp.take_along_axis(boxes, index[..., None], axis=1))
        tgt = jnp.take_along_axis(feat, index[..., None], axis=1)
        query_pos = MLP(self.d_model, self.d_model, 2, dtype=dt, name="query_pos_embed")(
            box_sine_encoding(ref, self.d_model // 4).astype(dt)
        )
        return tgt, query_pos, ref, index, dict(logits=logits, boxes=boxes, query_valid=valid)


def token_anchors(fmask: jax.Array) -> jax.Array:
    """The anchor box of every feature token: ``fmask bool[B, h, w]`` → ``[B, h·w, 4]``.

    In units of the real (unpadded) feature map: token ``(i, j)`` of ``rows × cols`` real tokens
    (``ceil(H/stride)`` rows) is centred at ``((j + ½)/cols, (i + ½)/rows)``, :data:`ANCHOR_CELLS`
    cells wide and high (normalised cxcywh, sizes clipped to 1); when the image is not a multiple
    of the stride, the last cell is partly outside it and the learned box offsets absorb the
    difference. Padded tokens get centres beyond 1.
    """
    b, h, w = fmask.shape
    rows = jnp.maximum(jnp.sum(jnp.any(fmask, axis=2), axis=1), 1).astype(jnp.float32)  # [B]
    cols = jnp.maximum(jnp.sum(jnp.any(fmask, axis=1), axis=1), 1).astype(jnp.float32)
    cy = (jnp.arange(h, dtype=jnp.float32)[None, :, None] + 0.5) / rows[:, None, None]
    cx = (jnp.arange(w, dtype=jnp.float32)[None, None, :] + 0.5) / cols[:, None, None]
    bw = jnp.minimum(ANCHOR_CELLS / cols, 1.0)[:, None, None]
    bh = jnp.minimum(ANCHOR_CELLS / rows, 1.0)[:, None, None]
    anchors = jnp.stack(jnp.broadcast_arrays(cx, cy, bw, bh), axis=-1)
    return anchors.reshape(b, h * w, 4)


def _peaks_first(score: jax.Array, fmask: jax.Array) -> jax.Array:
    """Selection key of the tokens: ``score [B, L]`` in [0, 1] → ``[B, L]``, local maxima first.

    A token whose score is the maximum of its 3×3 neighbourhood ranks above every other (key
    ``score + 1``), so the selected queries spread over distinct objects before a second token of
    the same object is taken (CenterNet's peak extraction); padded tokens rank last (−1).
    """
    b, h, w = fmask.shape
    grid = jnp.where(fmask, score.reshape(b, h, w), -1.0)
    pooled = jax.lax.reduce_window(grid, -jnp.inf, jax.lax.max, (1, 3, 3), (1, 1, 1), "SAME")
    key = jnp.where(fmask, grid + (grid >= pooled).astype(grid.dtype), -1.0)
    return key.reshape(b, h * w)


def _inverse_sigmoid(x: jax.Array) -> jax.Array:
    x = jnp.clip(x, _LOGIT_EPS, 1 - _LOGIT_EPS)
    return jnp.log(x) - jnp.log1p(-x)


class RoIRotationFeatures(nn.Module):
    """``rotation_input="roi"``: the decoder's boxes (gradient stopped) sampled from a backbone map
    of stride ``stride`` (C3: 8, C2: 4, C1: 2) on a ``size × size`` grid
    (:func:`~transpose_jax.models.roi.roi_align`), then ``blocks`` blocks of a 3×3 convolution
    and a strided one with ReLU — ``width`` channels (0: the map's) doubling from block to block
    — and a dense layer → ``[..., d_model]`` per query. The defaults (8, the map's width, one
    block) are the small head; more blocks give it the depth of a crop CNN.

    With ``coords`` a 1×1 convolution after the first 3×3 one predicts, at every sample, the
    model coordinates of the surface seen there divided by the class's radius (3 channels, the
    ``coords`` loss term's target), and the next convolution reads them beside the features: the
    rotation is then read from a dense 2D–3D correspondence map (CDPN, GDR-Net) rather than
    from appearance alone.
    """

    d_model: int
    stride: int = 8
    size: int = 8
    width: int = 0
    blocks: int = 1
    coords: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self, fmap: jax.Array, boxes: jax.Array, size: jax.Array
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """``fmap [B, h, w, C]``, ``boxes [L, B, Q, 4]``, ``size [B, 2]`` → ``[L, B, Q, d]``, and
        with ``coords`` also the coordinates ``[L, B, Q, S, S, 3]``."""
        x = roi_align(fmap, jax.lax.stop_gradient(boxes), size, self.stride, self.size)
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:])
        width = self.width or fmap.shape[-1]
        xyz = None
        for block in range(self.blocks):
            channels = width * 2**block
            for j, stride in enumerate((1, 2)):
                conv = nn.Conv(
                    channels, (3, 3), strides=stride, dtype=self.dtype, name=f"conv_{2 * block + j}"
                )
                x = nn.relu(conv(x))
                if self.coords and xyz is None:
                    xyz = nn.Conv(3, (1, 1), dtype=self.dtype, name="coords")(x)
                    x = jnp.concatenate([x, xyz], axis=-1)
        x = nn.Dense(self.d_model, dtype=self.dtype, name="proj")(x.reshape(x.shape[0], -1))
        x = nn.relu(x).reshape(*lead, self.d_model)
        if xyz is None:
            return x
        return x, xyz.reshape(*lead, self.size, self.size, 3)


def _box_rays(
    boxes: jax.Array, image: jax.Array, mask: jax.Array | None, K: jax.Array
) -> jax.Array:
    """``boxes [L, B, Q, 4]`` → ``[L, B, Q, 3]``: the camera ray ``K⁻¹ (u, v, 1)`` through each
    box centre (gradient stopped), ``(u, v) = (cx, cy) · (W, H)`` of the unpadded image (the
    pipeline's boxes are in K's pixel-centre coordinates, :func:`data.resize.resize`)."""
    size = unpadded_size(image.shape, mask)
    uv = jax.lax.stop_gradient(boxes[..., :2]) * size[None, :, None, :]
    ones = jnp.ones(uv.shape[:-1], uv.dtype)
    return geometry.backproject(uv, ones, jnp.asarray(K, jnp.float32)[None, :, None])


def _centre_depth(
    raw: jax.Array, image: jax.Array, mask: jax.Array | None, K: jax.Array
) -> jax.Array:
    """``raw [L, B, Q, 3]`` → ``t [L, B, Q, 3]``: ``uv = sigmoid(raw[:2]) · (W, H)`` of the unpadded
    image, ``z = exp(clip(raw[2], ±6))``, ``t = backproject(uv, z, K)`` (paper eq. 11–12)."""
    size = unpadded_size(image.shape, mask)
    uv = jax.nn.sigmoid(raw[..., :2]) * size[None, :, None, :]
    z = jnp.exp(jnp.clip(raw[..., 2], -_LOG_DEPTH_CLIP, _LOG_DEPTH_CLIP))
    return geometry.backproject(uv, z, jnp.asarray(K, jnp.float32)[None, :, None])
