"""DETR transformer: encoder over the flattened feature map, decoder over learned object queries.

TransPose (arXiv 2307.05561, Sec. III-A) uses DETR's encoder–decoder unchanged: multi-head
attention ``softmax(Q Kᵀ / sqrt(d_h)) V`` (Vaswani et al., eq. 1), position encodings added to the
queries and keys only (never the values), residual + LayerNorm after each sub-layer (post-norm,
DETR's default; ``pre_norm`` normalises before), ReLU FFN. The decoder returns every layer's
output, each through the shared final LayerNorm, for the auxiliary losses.

Parameter names mirror DETR's PyTorch module tree so :mod:`transpose_jax.convert` maps by name:
``encoder/layers_{i}/{self_attn/{q,k,v,out}_proj, linear1, linear2, norm1, norm2}``,
``decoder/layers_{i}/{self_attn, multihead_attn, linear1, linear2, norm1, norm2, norm3}``,
``decoder/norm`` and, with ``pre_norm``, ``encoder/norm``. Dense kernels are ``[in, out]``.

Sequences are ``[B, L, d]``; ``valid [B, L]`` is True for real (unpadded) keys.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from transpose_jax.models import matmul

LN_EPS = 1e-5  # torch.nn.LayerNorm's default (flax's is 1e-6)

_xavier = nn.initializers.xavier_uniform()


def _dense(features: int, name: str, dtype: Any) -> nn.Dense:
    return nn.Dense(
        features, dtype=dtype, kernel_init=_xavier, dot_general=matmul.dot_general, name=name
    )


def _layer_norm(name: str, dtype: Any) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LN_EPS, dtype=dtype, name=name)


def _with_pos(x: jax.Array, pos: jax.Array | None) -> jax.Array:
    return x if pos is None else x + pos.astype(x.dtype)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with torch ``nn.MultiheadAttention``'s math (scale on q after bias).

    Attention weights are computed in float32 whatever ``dtype``; dropout acts on them as in torch.
    """

    d_model: int
    num_heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        query: jax.Array,
        key: jax.Array,
        value: jax.Array,
        valid: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """Attend: ``query [B, Lq, d]``, ``key``/``value [B, Lk, d]`` → ``[B, Lq, d]``.

        ``valid bool[B, Lk]`` is True on real keys (None = all real).
        """
        if self.d_model % self.num_heads:
            raise ValueError(
                f"MultiHeadAttention: d_model={self.d_model} not divisible by "
                f"num_heads={self.num_heads}"
            )
        h, dh = self.num_heads, self.d_model // self.num_heads
        q = _dense(self.d_model, "q_proj", self.dtype)(query) * dh**-0.5
        k = _dense(self.d_model, "k_proj", self.dtype)(key)
        v = _dense(self.d_model, "v_proj", self.dtype)(value)
        q = q.reshape(*q.shape[:2], h, dh)
        k = k.reshape(*k.shape[:2], h, dh)
        v = v.reshape(*v.shape[:2], h, dh)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        if valid is not None:
            logits = jnp.where(valid[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        weights = jax.nn.softmax(logits, axis=-1)
        weights = nn.Dropout(self.dropout)(weights, deterministic=deterministic)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights.astype(v.dtype), v)
        return _dense(self.d_model, "out_proj", self.dtype)(out.reshape(*out.shape[:2], -1))


class EncoderLayer(nn.Module):
    """Self-attention + FFN over the image tokens (DETR ``TransformerEncoderLayer``)."""

    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        src: jax.Array,
        pos: jax.Array | None = None,
        valid: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """``src [B, L, d]``, ``pos [B, L, d]``, ``valid bool[B, L]`` → ``[B, L, d]``."""
        drop = nn.Dropout(self.dropout, deterministic=deterministic)
        attn = MultiHeadAttention(
            self.d_model, self.num_heads, self.dropout, self.dtype, name="self_attn"
        )
        norm1, norm2 = _layer_norm("norm1", self.dtype), _layer_norm("norm2", self.dtype)

        def ffn(x: jax.Array) -> jax.Array:
            x = nn.relu(_dense(self.ffn_dim, "linear1", self.dtype)(x))
            return _dense(self.d_model, "linear2", self.dtype)(drop(x))

        if self.pre_norm:
            x = norm1(src)
            qk = _with_pos(x, pos)
            src = src + drop(attn(qk, qk, x, valid, deterministic=deterministic))
            return src + drop(ffn(norm2(src)))
        qk = _with_pos(src, pos)
        src = norm1(src + drop(attn(qk, qk, src, valid, deterministic=deterministic)))
        return norm2(src + drop(ffn(src)))


class DecoderLayer(nn.Module):
    """Query self-attention, cross-attention to the memory, FFN (DETR
    ``TransformerDecoderLayer``)."""

    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        tgt: jax.Array,
        memory: jax.Array,
        pos: jax.Array | None = None,
        query_pos: jax.Array | None = None,
        memory_valid: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """``tgt [B, Q, d]``, ``memory [B, L, d]``, ``pos [B, L, d]``, ``query_pos [B, Q, d]``,
        ``memory_valid bool[B, L]`` → ``[B, Q, d]``."""
        drop = nn.Dropout(self.dropout, deterministic=deterministic)
        args = (self.d_model, self.num_heads, self.dropout, self.dtype)
        self_attn = MultiHeadAttention(*args, name="self_attn")
        cross_attn = MultiHeadAttention(*args, name="multihead_attn")
        norm1, norm2, norm3 = (_layer_norm(f"norm{i}", self.dtype) for i in (1, 2, 3))

        def ffn(x: jax.Array) -> jax.Array:
            x = nn.relu(_dense(self.ffn_dim, "linear1", self.dtype)(x))
            return _dense(self.d_model, "linear2", self.dtype)(drop(x))

        def attend(x: jax.Array) -> jax.Array:  # x is the (normalised) tgt
            qk = _with_pos(x, query_pos)
            return self_attn(qk, qk, x, deterministic=deterministic)

        def cross(x: jax.Array) -> jax.Array:
            q, k = _with_pos(x, query_pos), _with_pos(memory, pos)
            return cross_attn(q, k, memory, memory_valid, deterministic=deterministic)

        if self.pre_norm:
            tgt = tgt + drop(attend(norm1(tgt)))
            tgt = tgt + drop(cross(norm2(tgt)))
            return tgt + drop(ffn(norm3(tgt)))
        tgt = norm1(tgt + drop(attend(tgt)))
        tgt = norm2(tgt + drop(cross(tgt)))
        return norm3(tgt + drop(ffn(tgt)))


class Encoder(nn.Module):
    """A stack of :class:`EncoderLayer` (``layers_{i}``); with ``pre_norm`` a final ``norm``."""

    num_layers: int = 6
    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        src: jax.Array,
        pos: jax.Array | None = None,
        valid: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """``src [B, L, d]``, ``pos [B, L, d]``, ``valid bool[B, L]`` → memory ``[B, L, d]``."""
        args = (self.d_model, self.num_heads, self.ffn_dim, self.dropout, self.pre_norm)
        for i in range(self.num_layers):
            src = EncoderLayer(*args, self.dtype, name=f"layers_{i}")(
                src, pos, valid, deterministic=deterministic
            )
        return _layer_norm("norm", self.dtype)(src) if self.pre_norm else src


class Decoder(nn.Module):
    """A stack of :class:`DecoderLayer` (``layers_{i}``) and the shared final ``norm``."""

    num_layers: int = 6
    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        tgt: jax.Array,
        memory: jax.Array,
        pos: jax.Array | None = None,
        query_pos: jax.Array | None = None,
        memory_valid: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """Returns every layer's normalised output, ``[num_layers, B, Q, d]``."""
        norm = _layer_norm("norm", self.dtype)
        args = (self.d_model, self.num_heads, self.ffn_dim, self.dropout, self.pre_norm)
        outputs = []
        for i in range(self.num_layers):
            tgt = DecoderLayer(*args, self.dtype, name=f"layers_{i}")(
                tgt, memory, pos, query_pos, memory_valid, deterministic=deterministic
            )
            outputs.append(norm(tgt))
        return jnp.stack(outputs)


class Transformer(nn.Module):
    """Encoder (``num_encoder_layers``) + decoder (``num_decoder_layers``), DETR defaults.

    ``__call__`` is DETR's transformer (decoder input 0, ``query_embed`` as the query positions);
    :meth:`encode` and :meth:`decode` expose the two halves for queries built from the memory
    (``TransPose(query_selection="encoder")``).
    """

    d_model: int = 256
    num_heads: int = 8
    num_encoder_layers: int = 6
    num_decoder_layers: int = 6
    ffn_dim: int = 2048
    dropout: float = 0.1
    pre_norm: bool = False
    dtype: Any = jnp.float32

    def setup(self) -> None:
        kw = dict(
            d_model=self.d_model, num_heads=self.num_heads, ffn_dim=self.ffn_dim,
            dropout=self.dropout, pre_norm=self.pre_norm, dtype=self.dtype,
        )  # fmt: skip
        self.encoder = Encoder(self.num_encoder_layers, **kw)
        self.decoder = Decoder(self.num_decoder_layers, **kw)

    def encode(
        self, src: jax.Array, pos: jax.Array, valid: jax.Array | None = None, *, train: bool = False
    ) -> jax.Array:
        """``src [B, L, d]``, ``pos [B, L, d]``, ``valid bool[B, L]`` → memory ``[B, L, d]``."""
        return self.encoder(src, pos, valid, deterministic=not train)

    def decode(
        self,
        tgt: jax.Array,
        memory: jax.Array,
        pos: jax.Array,
        query_pos: jax.Array,
        valid: jax.Array | None = None,
        *,
        train: bool = False,
    ) -> jax.Array:
        """``tgt``, ``query_pos [B, Q, d]`` over ``memory``/``pos [B, L, d]`` →
        ``hs [num_decoder_layers, B, Q, d]``."""
        return self.decoder(tgt, memory, pos, query_pos, valid, deterministic=not train)

    def __call__(
        self,
        src: jax.Array,
        pos: jax.Array,
        query_embed: jax.Array,
        valid: jax.Array | None = None,
        *,
        train: bool = False,
    ) -> tuple[jax.Array, jax.Array]:
        """Encode the image tokens, decode the queries.

        Args:
          src: ``[B, L, d]`` projected, flattened feature map.
          pos: ``[B, L, d]`` position encoding of ``src``.
          query_embed: ``[Q, d]`` learned query positions (the decoder input itself starts at 0).
          valid: ``bool[B, L]``, True on real tokens; None = all real.
          train: enables dropout (rng ``"dropout"``).
        Returns:
          ``(hs [num_decoder_layers, B, Q, d], memory [B, L, d])``; ``hs[i]`` is layer i's
          output after the decoder's final LayerNorm.
        """
        memory = self.encode(src, pos, valid, train=train)
        query_pos = jnp.broadcast_to(query_embed, (src.shape[0], *query_embed.shape))
        tgt = jnp.zeros_like(query_pos, dtype=memory.dtype)
        return self.decode(tgt, memory, pos, query_pos, valid, train=train), memory
