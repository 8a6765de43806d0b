"""The accelerated MobileSAM modules compute the same function as kornia's."""

import copy

import numpy as np
import pytest
import torch

from gscd.models import segmenter as segm
from gscd.models.sam_fast import accelerate_mask_decoder, accelerate_tiny_vit


def _random_mobile_sam():
    from kornia.contrib.visual_prompter import VisualPrompter
    from kornia.models.sam import SamConfig

    torch.manual_seed(0)
    return VisualPrompter(SamConfig(model_type="mobile_sam")).model.eval()


def _random_mobile_sam_encoder():
    enc = _random_mobile_sam().image_encoder
    # Non-trivial norms and attention biases, so folding and the bias gather are exercised.
    for m in enc.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
        if hasattr(m, "attention_biases"):
            m.attention_biases.data.normal_(0, 1)
    return enc


@torch.no_grad()
def test_accelerated_encoder_matches_reference():
    ref = _random_mobile_sam_encoder()
    fast = copy.deepcopy(ref)
    counts = accelerate_tiny_vit(fast)
    assert counts == {"conv_bn": 27, "attention": 10, "gelu": 23}  # MobileSAM's TinyViT-5M
    x = torch.randn(1, 3, 1024, 1024)
    a, b = ref(x), fast(x)
    assert a.shape == b.shape == (1, 256, 64, 64)
    assert ((a - b).abs().max() / a.abs().max()) < 1e-4


@torch.no_grad()
def test_window_attention_equals_fused_attention_bit_for_bit():
    """The window attention without the masked-row check gives F.scaled_dot_product_attention's
    result exactly (the speed-up must not change any artifact)."""
    import torch.nn.functional as F

    from gscd.models import sam_fast

    att = next(m for m in _random_mobile_sam_encoder().modules() if type(m).__name__ == "Attention")
    sam_fast._gather_bias(att)
    B, N, C = 4, att.attention_bias_idxs.shape[0], att.qkv.in_features
    x = torch.randn(B, N, C)
    qkv = att.qkv(att.norm(x)).unflatten(-1, (att.num_heads, -1)).permute(0, 2, 1, 3)
    q, k, v = qkv.split([att.key_dim, att.key_dim, att.d], dim=3)
    fused = F.scaled_dot_product_attention(q, k, v, attn_mask=att._bias_nn, scale=att.scale)
    want = att.proj(fused.transpose(1, 2).reshape(B, N, att.dh))
    assert torch.equal(sam_fast._window_attention(att, x), want)


@torch.no_grad()
def test_accelerated_mask_decoder_matches_reference():
    sam = _random_mobile_sam()
    ref = sam.mask_decoder
    fast = copy.deepcopy(ref)
    # 2 two-way blocks x 3 + the final one; predict_masks swapped
    assert accelerate_mask_decoder(fast) == {"attention": 7, "predict_masks": 1}
    emb = torch.randn(1, 256, 64, 64)
    pe = sam.prompt_encoder.get_dense_pe()
    sparse, dense = sam.prompt_encoder(points=None, boxes=torch.tensor([[100.0, 200, 500, 700], [0, 0, 64, 64]]),
                                       masks=None)
    (ma, ia), (mb, ib) = ref(emb, pe, sparse, dense, True), fast(emb, pe, sparse, dense, True)
    assert ma.shape == mb.shape == (2, 3, 256, 256)
    assert ((ma - mb).abs().max() / ma.abs().max()) < 1e-4 and torch.allclose(ia, ib, atol=1e-5)


@torch.no_grad()
def test_shared_prompt_work_is_bit_for_bit_per_prompt_work():
    """predict_masks without per-prompt copies gives kornia's predict_masks (on the same fused
    attention) exactly, for boxes and points, a channels-last embedding as the encoder gives,
    and falls back to kornia's path where prompts bring their own dense embeddings."""
    sam = _random_mobile_sam()
    dec = sam.mask_decoder
    assert accelerate_mask_decoder(dec)["predict_masks"] == 1
    emb = torch.randn(1, 256, 64, 64).contiguous(memory_format=torch.channels_last)
    pe = sam.prompt_encoder.get_dense_pe()
    boxes = torch.tensor([[100.0, 200, 500, 700], [0, 0, 64, 64], [300, 20, 900, 400]])
    points = (torch.tensor([[[200.0, 300]], [[800, 100]]]), torch.tensor([[1], [1]]))
    for prompt in (dict(points=None, boxes=boxes), dict(points=points, boxes=None)):
        sparse, dense = sam.prompt_encoder(**prompt, masks=None)
        ma, ia = dec._kornia_predict_masks(emb, pe, sparse, dense)
        mb, ib = dec.predict_masks(emb, pe, sparse, dense)
        assert ma.shape == mb.shape and torch.equal(ma, mb) and torch.equal(ia, ib)
    dense = torch.randn(len(boxes), 256, 64, 64)  # a mask prompt per box: nothing shared
    sparse, _ = sam.prompt_encoder(points=None, boxes=boxes, masks=None)
    ma, _ = dec._kornia_predict_masks(emb, pe, sparse, dense)
    assert torch.equal(dec.predict_masks(emb, pe, sparse, dense)[0], ma)


def test_accelerate_refuses_training_mode():
    enc = _random_mobile_sam_encoder().train()
    with pytest.raises(AssertionError, match="eval"):
        accelerate_tiny_vit(enc)


def test_mobilesam_accelerated_embedding_and_masks_match_reference():
    fast = segm.get_segmenter("mobilesam")
    ref = segm.MobileSamSegmenter(accelerate=False)
    H, W = 240, 320
    yy, xx = np.mgrid[:H, :W]
    img = np.full((H, W, 3), (90, 110, 130), np.uint8)
    img[((xx - 200) ** 2 / 50 ** 2 + (yy - 120) ** 2 / 40 ** 2) < 1] = (230, 60, 40)
    img[20:90, 30:110] = (40, 160, 60)
    ea, eb = ref.embed(img), fast.embed(img)
    assert ((ea - eb).abs().max() / ea.abs().max()) < 1e-4
    boxes = np.array([[145, 75, 255, 165], [25, 15, 115, 95]], np.float32)
    ma, sa = ref.segment(img, boxes, embedding=ea)
    mb, sb = fast.segment(img, boxes, embedding=eb)
    assert (ma != mb).sum() <= 5 and np.allclose(sa, sb, atol=1e-3)
