"""Inference-only speed-ups of kornia's MobileSAM modules, computing the same function.

``accelerate_sam(model)`` changes the model in place:
- image encoder (TinyViT): every ``ConvBN`` (convolution then eval-mode batch norm) becomes one
  convolution with the norm folded into its weight and bias; every window ``Attention`` runs
  the operations of ``F.scaled_dot_product_attention``'s CPU path with its relative-position
  bias gathered once, instead of gathering the bias on every call, and without that path's check
  for fully masked rows; every GELU writes over its input; the weights go to channels-last, the
  layout oneDNN's CPU convolutions are fastest in;
- mask decoder: its two-way transformer's attention layers run fused attention, and the work
  every prompt of one image shares is done once (`_predict_masks`): the first block's image
  keys are the same for every prompt, so their projections are computed for one copy and
  broadcast, the image embedding and its positional encoding are not copied per prompt, and
  each block adds the encoding to the keys once instead of twice.

Measured on the 2-core machine (a 320x240 image, 1024x1024 encoder input), run alternately
with the unchanged model: 2 threads 2.13-2.19 s -> 1.59-1.76 s per embedding and 0.085 s ->
0.072 s per box prompt; one thread gains less (2.36 -> 2.04 s). The attention without the
masked-row check and the in-place GELU (a session later, one thread, with
`gscd.runtime.tune_allocator`): 1.61-1.62 s -> 1.52-1.53 s, embeddings bit for bit equal.
Outputs agree with the unchanged modules to ~5e-6 relative (float rounding of the folded norms;
``tests/models/test_sam_fast.py`` compares them).
Modules it does not recognise are left as they are, so a kornia that renames them loses speed,
not correctness.
"""

from __future__ import annotations

import math
import types

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

_WINDOW_ATTN_FIELDS = ("norm", "qkv", "proj", "num_heads", "key_dim", "d", "dh", "scale", "attention_biases",
                       "attention_bias_idxs")
_DECODER_ATTN_FIELDS = ("q_proj", "k_proj", "v_proj", "out_proj", "num_heads")


def _fold_conv_bn(module: nn.Module) -> int:
    """Fold each eval-mode (conv, BatchNorm2d) pair named ``c``/``bn`` into the conv; returns the count."""
    n = 0
    for m in module.modules():
        conv, bn = getattr(m, "c", None), getattr(m, "bn", None)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            m.c = fuse_conv_bn_eval(conv, bn)
            m.bn = nn.Identity()
            n += 1
    return n


def _window_attention(self, x: torch.Tensor) -> torch.Tensor:
    """TinyViT window attention: x (B, N, C) -> (B, N, C)."""
    B, N, _ = x.shape
    qkv = self.qkv(self.norm(x)).unflatten(-1, (self.num_heads, -1)).permute(0, 2, 1, 3)
    q, k, v = qkv.split([self.key_dim, self.key_dim, self.d], dim=3)
    # The operations of F.scaled_dot_product_attention's CPU path with a float mask, in its order
    # (so bit for bit its result), less the check for rows masked out everywhere (the bias is
    # finite): that check (all / where / isneginf) took 40 % of the attention's time.
    f = math.sqrt(self.scale)
    attn = torch.matmul(q * f, k.transpose(-2, -1) * f)
    attn.add_(self._bias_nn)
    out = torch.matmul(attn.softmax(-1), v)
    return self.proj(out.transpose(1, 2).reshape(B, N, self.dh))


def _decoder_attention(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """SAM decoder attention: q (B, Nq, D), k and v (B, Nk, D) -> (B, Nq, D)."""
    q, k, v = self.q_proj(q), self.k_proj(k), self.v_proj(v)
    B, Nq, C = q.shape
    h = self.num_heads

    def heads(t):
        return t.view(B, t.shape[1], h, C // h).transpose(1, 2)

    out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
    return self.out_proj(out.transpose(1, 2).reshape(B, Nq, C))


def _attend(attn: nn.Module, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """`_decoder_attention` on inputs already projected; a batch of 1 broadcasts to the others'.

    q (B or 1, Nq, C), k and v (B or 1, Nk, C) -> (B, Nq, D).
    """
    B, h = max(q.shape[0], k.shape[0]), attn.num_heads

    def heads(t):
        return t.view(t.shape[0], t.shape[1], h, t.shape[2] // h).transpose(1, 2).expand(B, -1, -1, -1)

    out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
    return attn.out_proj(out.transpose(1, 2).reshape(B, q.shape[1], -1))


def _two_way_block(blk: nn.Module, queries, keys, query_pe, key_pe):
    """kornia's ``TwoWayAttentionBlock.forward`` where ``keys`` and ``key_pe`` may have batch 1.

    queries, query_pe (B, T, D); keys (B or 1, N, D); key_pe (1, N, D) -> queries (B, T, D),
    keys (B, N, D). With keys of batch 1 (the first block) their projections run once.
    """
    if blk.skip_first_layer_pe:
        queries = blk.self_attn(q=queries, k=queries, v=queries)
    else:
        q = queries + query_pe
        queries = queries + blk.self_attn(q=q, k=q, v=queries)
    queries = blk.norm1(queries)
    k = keys + key_pe  # the block's keys do not change until its last step: one sum serves both
    a = blk.cross_attn_token_to_image
    queries = blk.norm2(queries + _attend(a, a.q_proj(queries + query_pe), a.k_proj(k), a.v_proj(keys)))
    queries = blk.norm3(queries + blk.mlp(queries))
    b = blk.cross_attn_image_to_token
    out = _attend(b, b.q_proj(k), b.k_proj(queries + query_pe), b.v_proj(queries))
    return queries, blk.norm4(keys + out)


def _predict_masks(self, image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embeddings):
    """kornia's ``MaskDecoder.predict_masks`` without a per-prompt copy of the image.

    image_embeddings, image_pe (1, C, h, w); sparse (K, P, C); dense (K, C, h, w), the same for
    every prompt (the prompt encoder's no-mask embedding, expanded) -> masks (K, M, 4h, 4w),
    IoU (K, M). Other inputs take kornia's path.
    """
    dense = dense_prompt_embeddings
    if image_embeddings.shape[0] != 1 or image_pe.shape[0] != 1 or not (
            dense.shape[0] == 1 or dense.stride(0) == 0 or bool((dense == dense[:1]).all())):
        return self._kornia_predict_masks(image_embeddings, image_pe, sparse_prompt_embeddings, dense)
    t = self.transformer
    output_tokens = torch.cat([self.iou_token.weight, self.mask_tokens.weight], dim=0)
    tokens = torch.cat((output_tokens[None].expand(sparse_prompt_embeddings.size(0), -1, -1),
                        sparse_prompt_embeddings), dim=1)
    # NCHW-contiguous as kornia's per-prompt copy is, so each projection sees the same layout
    # (a matrix product's rounding depends on it) and the masks are bit for bit kornia's.
    src = (image_embeddings + dense[:1]).contiguous()
    _, c, h, w = src.shape
    keys, pe = src.flatten(2).permute(0, 2, 1), image_pe.flatten(2).permute(0, 2, 1)
    queries = tokens
    for layer in t.layers:
        queries, keys = _two_way_block(layer, queries, keys, tokens, pe)
    queries = t.norm_final_attn(queries + t.final_attn_token_to_image(q=queries + tokens, k=keys + pe, v=keys))
    b = len(tokens)
    iou_token_out, mask_tokens_out = queries[:, 0, :], queries[:, 1:(1 + self.num_mask_tokens), :]
    upscaled = self.output_upscaling(keys.transpose(1, 2).view(b, c, h, w))
    hyper_in = torch.stack([mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(self.output_hypernetworks_mlps)], 1)
    b, c, h, w = upscaled.shape
    masks = (hyper_in @ upscaled.view(b, c, h * w)).view(b, hyper_in.shape[1], h, w)
    return masks, self.iou_prediction_head(iou_token_out)


_DECODER_FIELDS = ("transformer", "iou_token", "mask_tokens", "num_mask_tokens", "output_upscaling",
                   "output_hypernetworks_mlps", "iou_prediction_head")
_BLOCK_FIELDS = ("self_attn", "norm1", "cross_attn_token_to_image", "norm2", "mlp", "norm3", "norm4",
                 "cross_attn_image_to_token", "skip_first_layer_pe")


def _swap_predict_masks(decoder: nn.Module) -> int:
    """Give ``decoder`` `_predict_masks` when it has kornia's layout (1), else leave it (0)."""
    t = getattr(decoder, "transformer", None)
    if not (all(hasattr(decoder, f) for f in _DECODER_FIELDS) and hasattr(t, "layers")
            and hasattr(t, "final_attn_token_to_image") and hasattr(t, "norm_final_attn")
            and all(all(hasattr(blk, f) for f in _BLOCK_FIELDS) for blk in t.layers)):
        return 0
    decoder._kornia_predict_masks = decoder.predict_masks
    decoder.predict_masks = types.MethodType(_predict_masks, decoder)
    return 1


class _GeluInPlace(nn.Module):
    """Exact (erf) GELU written over its input: saves a fresh output buffer per call (the first
    stage's are 64 MiB). Only where nothing else reads the input, which holds for every GELU
    module of TinyViT (each takes a fresh convolution, linear or sum output)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.aten.gelu_(x)


def _gelu_in_place(module: nn.Module) -> int:
    """Swap every exact ``nn.GELU`` child module for `_GeluInPlace`; returns the count."""
    n = 0
    for m in list(module.modules()):
        for name, child in list(m.named_children()):
            if type(child) is nn.GELU and child.approximate == "none":
                setattr(m, name, _GeluInPlace())
                n += 1
    return n


def _gather_bias(m: nn.Module) -> None:
    # (heads, N, N): the bias never changes at inference, so it is gathered once.
    m._bias_nn = m.attention_biases[:, m.attention_bias_idxs].detach().contiguous()


def _swap_attention(module: nn.Module, fields: tuple[str, ...], forward, prepare=None) -> int:
    """Give every ``Attention`` with ``fields`` the ``forward`` (after ``prepare(m)``); the count."""
    n = 0
    for m in module.modules():
        if type(m).__name__ == "Attention" and all(hasattr(m, f) for f in fields):
            if prepare is not None:
                prepare(m)
            m.forward = types.MethodType(forward, m)
            n += 1
    return n


@torch.no_grad()
def accelerate_tiny_vit(encoder: nn.Module) -> dict[str, int]:
    """Speed up an eval-mode TinyViT encoder in place; returns how many modules each change touched.

    The encoder must not be trained afterwards (folded norms, frozen attention biases).
    """
    assert not encoder.training, "accelerate_tiny_vit: call encoder.eval() first"
    counts = {"conv_bn": _fold_conv_bn(encoder),
              "attention": _swap_attention(encoder, _WINDOW_ATTN_FIELDS, _window_attention, _gather_bias),
              "gelu": _gelu_in_place(encoder)}
    encoder.to(memory_format=torch.channels_last)
    return counts


@torch.no_grad()
def accelerate_mask_decoder(decoder: nn.Module) -> dict[str, int]:
    """Fused attention and shared per-image work in SAM's mask decoder, in place; returns the
    number of attention layers swapped and whether ``predict_masks`` was (1 or 0)."""
    assert not decoder.training, "accelerate_mask_decoder: call decoder.eval() first"
    return {"attention": _swap_attention(decoder, _DECODER_ATTN_FIELDS, _decoder_attention),
            "predict_masks": _swap_predict_masks(decoder)}


def accelerate_sam(model: nn.Module) -> dict[str, int]:
    """Both speed-ups on a kornia ``Sam`` model (``image_encoder``, ``mask_decoder``)."""
    enc = accelerate_tiny_vit(model.image_encoder)
    dec = accelerate_mask_decoder(model.mask_decoder)
    return {"encoder_conv_bn": enc["conv_bn"], "encoder_attention": enc["attention"], "encoder_gelu": enc["gelu"],
            "decoder_attention": dec["attention"], "decoder_predict_masks": dec["predict_masks"]}
