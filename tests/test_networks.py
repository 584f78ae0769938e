"""The paper's encoder/decoder sizes, bf16 autocast, and image checks."""
import pytest
import torch

from lgssm_ppl.config import ModelConfig
from lgssm_ppl.networks import (ConvDecoder, ConvEncoder, MLPDecoder, MLPEncoder, build_decoder,
                                build_encoder, check_images)

BATCH_SHAPES = [(), (4,), (3, 2)]


@pytest.mark.parametrize("batch_shape", BATCH_SHAPES, ids=str)
def test_conv_shapes(batch_shape):
    torch.manual_seed(0)
    enc, dec = ConvEncoder(2), ConvDecoder(2)
    x = torch.rand(*batch_shape, 2, 1, 64, 64)
    mean, scale = enc(x)
    assert mean.shape == scale.shape == (*batch_shape, 2, 2) and (scale > 0).all()
    y = dec(mean)
    assert y.shape == x.shape and y.dtype == torch.float32
    assert ((y >= 0) & (y <= 1)).all()


def test_paper_feature_map_sizes():
    """64 -> 31 -> 14 -> 6 -> 2 px (1024 features) and 1 -> 5 -> 13 -> 30 -> 64 px."""
    enc, dec = ConvEncoder(2), ConvDecoder(2)
    h, sizes = torch.rand(1, 1, 64, 64), []
    for layer in enc.features[:-1]:
        h = layer(h)
        sizes.append(h.shape[-1])
    h = dec.deconv[0](dec.fc(torch.zeros(1, 2))[..., None, None])  # on the 1x1 map
    sizes.append(h.shape[-1])
    for layer in dec.deconv[1:]:
        h = layer(h)
        sizes.append(h.shape[-1])
    assert sizes[::2] == [31, 14, 6, 2, 5, 13, 30, 64]  # each conv, then its ReLU
    assert enc.head.in_features == 1024 and dec.fc.out_features == 1024
    # the released code's encoder + decoder (without its separate R head): 4.25 M parameters
    n = sum(p.numel() for p in [*enc.parameters(), *dec.parameters()])
    assert n == (544 + 32832 + 131200 + 524544 + 4100) + (3072 + 3276928 + 204864 + 73760 + 1153)


@pytest.mark.parametrize("frames", [1, 6, 16], ids=str)
def test_decoder_equals_its_transposed_convolutions(frames):
    """The first layer's matrix-product form, the channels-last functional convolutions (16
    frames) and PyTorch's own kernels (fewer) equal the nn modules applied in order, encoder
    and decoder alike; the oneDNN switch is restored afterwards."""
    torch.manual_seed(0)
    enc, dec = ConvEncoder(2), ConvDecoder(2)
    a = torch.randn(frames, 1, 2)
    ref = torch.sigmoid(dec.deconv(dec.fc(a.reshape(frames, 2))[..., None, None]))
    torch.testing.assert_close(dec(a), ref.reshape(frames, 1, 1, 64, 64), atol=1e-5, rtol=1e-4)
    x = torch.rand(frames, 1, 1, 64, 64)
    ref = enc.head(enc.features(x.reshape(frames, 1, 64, 64)))[:, :2].reshape(frames, 1, 2)
    torch.testing.assert_close(enc(x)[0], ref, atol=1e-5, rtol=1e-4)
    assert torch.backends.mkldnn.enabled


def test_unsupported_sizes_are_clear_errors():
    with pytest.raises(ValueError, match="produce 64x64 images, got image_size 32"):
        ConvDecoder(2, image_size=32)
    with pytest.raises(ValueError, match="too small"):
        ConvEncoder(2, image_size=16, channels=(8, 8, 8, 8))
    with pytest.raises(ValueError, match="3 values"):
        ConvDecoder(2, channels=(64, 32))
    with pytest.raises(ValueError, match="unknown encoder 'resnet'; known encoders: conv, mlp"):
        build_encoder("resnet", ModelConfig())
    # the encoder computes its flattened size for other images
    assert ConvEncoder(2, image_size=48).head.in_features == 256


@pytest.mark.parametrize("frames", [3, 16], ids=str)
def test_bf16_autocast_close_to_fp32_and_returns_fp32(frames):
    """In training mode ``bf16=True`` runs the nets in bf16 (close to, not equal to, fp32;
    float32 out, gradients through both kernel paths); in eval mode exactly as fp32."""
    torch.manual_seed(0)
    cfg = ModelConfig(conv_bf16=False)
    enc, dec = build_encoder("conv", cfg), build_decoder("conv", cfg)
    x = torch.rand(frames, 1, 64, 64)
    m32, s32 = enc(x)
    y32 = dec(m32)
    enc.bf16 = dec.bf16 = True
    m16, s16 = enc(x)
    y16 = dec(m32)
    assert m16.dtype == s16.dtype == y16.dtype == torch.float32
    torch.testing.assert_close(m16, m32, atol=3e-2 * m32.abs().max().item(), rtol=0)
    torch.testing.assert_close(y16, y32, atol=1e-2, rtol=0)
    assert not torch.equal(m16, m32) and not torch.equal(y16, y32)
    (m16.sum() + y16.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in [*enc.parameters(), *dec.parameters()])
    enc.eval(), dec.eval()
    assert torch.equal(enc(x)[0], m32) and torch.equal(dec(m32), y32)


def test_mlp_pair_shapes():
    enc, dec = MLPEncoder(2, image_size=8), MLPDecoder(2, image_size=8)
    x = torch.rand(3, 5, 1, 8, 8)
    assert dec(enc(x)[0]).shape == x.shape


@pytest.mark.parametrize("x, match", [
    (torch.rand(2, 3, 64, 64), r"expected \(\*batch, T, 1, 64, 64\)"),
    ((torch.rand(2, 3, 1, 64, 64) * 255).to(torch.uint8), "x.float\\(\\) / 255"),
    (torch.full((2, 3, 1, 64, 64), float("nan")), "non-finite"),
    (torch.rand(2, 3, 1, 64, 64) * 2, r"expected \[0, 1\]"),
], ids=["shape", "uint8", "nan", "range"])
def test_check_images(x, match):
    with pytest.raises(ValueError, match=match):
        check_images(x, 1, 64)


def test_mlp_hidden_sets_the_width_of_the_mlp_nets():
    from lgssm_ppl.config import ModelConfig
    from lgssm_ppl.networks import build_decoder, build_encoder

    c = ModelConfig(image_size=16, encoder="mlp", decoder="mlp", mlp_hidden=48)
    enc, dec = build_encoder("mlp", c), build_decoder("mlp", c)
    assert enc.net[1].out_features == 48 and dec.net[0].out_features == 48
    assert build_encoder("mlp", ModelConfig(image_size=16)).net[1].out_features == 64  # default
    with pytest.raises(ValueError, match="mlp_hidden"):
        ModelConfig(mlp_hidden=0)
