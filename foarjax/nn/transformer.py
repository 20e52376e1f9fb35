"""DETR post-norm transformer with a single learned readout query (RISE / FoAR's token aggregator).

Params: {"encoder": {"layer0".."layerN-1": encoder layer}, "decoder": {"layer0"..: decoder layer,
"norm": final LayerNorm}, "readout_query": (1, D)}. Layer keys follow DETR's names (self_attn,
cross_attn, linear1, linear2, norm1..3) so that ported weights map one to one.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from foarjax.common.checks import check_array
from foarjax.nn.activations import dropout, relu
from foarjax.nn.attention import init_multihead_attention, multihead_attention
from foarjax.nn import init_random
from foarjax.nn.dense import dense, init_dense
from foarjax.nn.norm import init_layer_norm, layer_norm


@dataclasses.dataclass(frozen=True)
class TransformerConfig:
    """Sizes of one transformer; the defaults are the authors' (16.81 M parameters)."""

    d_model: int = 512
    num_heads: int = 8
    num_encoder_layers: int = 4
    num_decoder_layers: int = 1
    dim_feedforward: int = 2048
    dropout: float = 0.1

    def __post_init__(self):
        if self.d_model <= 0 or self.num_heads <= 0 or self.d_model % self.num_heads:
            raise ValueError(f"TransformerConfig: d_model={self.d_model} must be a positive multiple of "
                             f"num_heads={self.num_heads}")
        if self.num_encoder_layers < 0 or self.num_decoder_layers < 1 or self.dim_feedforward <= 0:
            raise ValueError("TransformerConfig: need num_encoder_layers >= 0, num_decoder_layers >= 1, "
                             "dim_feedforward > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"TransformerConfig: dropout must be in [0, 1), got {self.dropout}")


def _init_ffn(key, cfg: TransformerConfig) -> dict:
    key1, key2 = jax.random.split(key)
    # DETR xavier-initialises every >1-D tensor; Linear biases keep PyTorch's default.
    return {"linear1": init_dense(key1, cfg.d_model, cfg.dim_feedforward, w_init="xavier"),
            "linear2": init_dense(key2, cfg.dim_feedforward, cfg.d_model, w_init="xavier")}


def init_encoder_layer(key, cfg: TransformerConfig) -> dict:
    key_attn, key_ffn = jax.random.split(key)
    return {"self_attn": init_multihead_attention(key_attn, cfg.d_model, cfg.num_heads, out_init="xavier"),
            **_init_ffn(key_ffn, cfg),
            "norm1": init_layer_norm(cfg.d_model), "norm2": init_layer_norm(cfg.d_model)}


def init_decoder_layer(key, cfg: TransformerConfig) -> dict:
    key_self, key_cross, key_ffn = jax.random.split(key, 3)
    return {"self_attn": init_multihead_attention(key_self, cfg.d_model, cfg.num_heads, out_init="xavier"),
            "cross_attn": init_multihead_attention(key_cross, cfg.d_model, cfg.num_heads, out_init="xavier"),
            **_init_ffn(key_ffn, cfg),
            "norm1": init_layer_norm(cfg.d_model), "norm2": init_layer_norm(cfg.d_model),
            "norm3": init_layer_norm(cfg.d_model)}


def init_transformer(key, cfg: TransformerConfig) -> dict:
    """Encoder and decoder layers, the decoder's final LayerNorm and the readout query ~ N(0, 1)."""
    keys = jax.random.split(key, cfg.num_encoder_layers + cfg.num_decoder_layers + 1)
    encoder = {f"layer{i}": init_encoder_layer(keys[i], cfg) for i in range(cfg.num_encoder_layers)}
    decoder = {f"layer{i}": init_decoder_layer(keys[cfg.num_encoder_layers + i], cfg)
               for i in range(cfg.num_decoder_layers)}
    decoder["norm"] = init_layer_norm(cfg.d_model)
    return {"encoder": encoder, "decoder": decoder,
            "readout_query": init_random.normal(keys[-1], (1, cfg.d_model))}


def _split(key, n: int, active: bool):
    return list(jax.random.split(key, n)) if active else [None] * n


def _ffn(params: dict, x: jax.Array, cfg: TransformerConfig, key, train: bool) -> jax.Array:
    hidden = dropout(key, relu(dense(params["linear1"], x)), cfg.dropout, train)
    return dense(params["linear2"], hidden)


def _dropout_active(cfg: TransformerConfig, key, train: bool) -> bool:
    active = train and cfg.dropout > 0
    if active and key is None:
        raise ValueError("transformer: a PRNG key is required when train=True and dropout > 0")
    return active


def transformer_encoder_layer(params: dict, cfg: TransformerConfig, src: jax.Array, pos: jax.Array,
                              valid: jax.Array, *, key=None, train: bool = False) -> jax.Array:
    """Post-norm encoder layer. src, pos: (B, L, D); valid: (B, L) bool -> (B, L, D)."""
    keys = _split(key, 4, _dropout_active(cfg, key, train))
    qk = src + pos
    attn = multihead_attention(params["self_attn"], qk, qk, src, num_heads=cfg.num_heads, key_valid=valid,
                               dropout_rate=cfg.dropout, dropout_key=keys[0], train=train)
    src = layer_norm(params["norm1"], src + dropout(keys[1], attn, cfg.dropout, train))
    ffn = _ffn(params, src, cfg, keys[2], train)
    return layer_norm(params["norm2"], src + dropout(keys[3], ffn, cfg.dropout, train))


def transformer_decoder_layer(params: dict, cfg: TransformerConfig, tgt: jax.Array, query_pos: jax.Array,
                              memory: jax.Array, pos: jax.Array, memory_valid: jax.Array, *, key=None,
                              train: bool = False) -> jax.Array:
    """Post-norm decoder layer. tgt, query_pos: (B, Lq, D); memory, pos: (B, L, D); memory_valid (B, L)."""
    keys = _split(key, 6, _dropout_active(cfg, key, train))
    qk = tgt + query_pos
    attn = multihead_attention(params["self_attn"], qk, qk, tgt, num_heads=cfg.num_heads,
                               dropout_rate=cfg.dropout, dropout_key=keys[0], train=train)
    tgt = layer_norm(params["norm1"], tgt + dropout(keys[1], attn, cfg.dropout, train))
    cross = multihead_attention(params["cross_attn"], tgt + query_pos, memory + pos, memory,
                                num_heads=cfg.num_heads, key_valid=memory_valid, dropout_rate=cfg.dropout,
                                dropout_key=keys[2], train=train)
    tgt = layer_norm(params["norm2"], tgt + dropout(keys[3], cross, cfg.dropout, train))
    ffn = _ffn(params, tgt, cfg, keys[4], train)
    return layer_norm(params["norm3"], tgt + dropout(keys[5], ffn, cfg.dropout, train))


def transformer_readout(params: dict, cfg: TransformerConfig, src: jax.Array, pos: jax.Array, valid: jax.Array,
                        *, key=None, train: bool = False) -> jax.Array:
    """Tokens src (B, L, D) with positions pos (B, L, D) and mask valid (B, L) bool -> readout (B, D).

    Encoder (q = k = src + pos, v = src, padding keys masked, no final LayerNorm), then the decoder
    with tgt = 0 and query_pos = the learned readout query, then the decoder's final LayerNorm.
    A sample with no valid token still gives a finite readout (its cross-attention part is zero).
    """
    check_array("transformer_readout src", src, (None, None, cfg.d_model))
    check_array("transformer_readout pos", pos, src.shape)
    check_array("transformer_readout valid", valid, src.shape[:2], dtype_kind="b")
    active = _dropout_active(cfg, key, train)
    keys = _split(key, cfg.num_encoder_layers + cfg.num_decoder_layers, active)
    memory = src
    for i in range(cfg.num_encoder_layers):
        memory = transformer_encoder_layer(params["encoder"][f"layer{i}"], cfg, memory, pos, valid,
                                           key=keys[i], train=train)
    batch = src.shape[0]
    query_pos = jnp.broadcast_to(params["readout_query"].astype(src.dtype)[None], (batch, 1, cfg.d_model))
    tgt = jnp.zeros_like(query_pos)
    for i in range(cfg.num_decoder_layers):
        tgt = transformer_decoder_layer(params["decoder"][f"layer{i}"], cfg, tgt, query_pos, memory, pos, valid,
                                        key=keys[cfg.num_encoder_layers + i], train=train)
    return layer_norm(params["decoder"]["norm"], tgt)[:, 0]
