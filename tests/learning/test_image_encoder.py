"""The image encoder's fast paths compute what the plain formulas do: the spatial softmax
with the temperature on its weight (in either memory layout), and CPU batches in chunks."""

import pytest
import torch

from learning.models.vision import CHUNK_BYTES, ImageEncoder


def plain_spatial_softmax(pool, maps):
    """The textbook read-out: 1x1 conv (with its bias), / temperature, softmax over positions,
    the expected (x, y) of each keypoint map."""
    logits = pool.keypoints(maps).flatten(2) / pool.log_temperature.exp()
    attention = torch.softmax(logits, dim=-1)
    return torch.cat([attention @ pool.pos_x, attention @ pool.pos_y], dim=-1)


def encoder(kind="conv", side=64):
    torch.manual_seed(0)
    enc = ImageEncoder((side, side, 3), kind)
    with torch.no_grad():
        enc.pool.log_temperature.fill_(-0.5)
        enc.pool.keypoints.bias.uniform_(-3, 3)  # a softmax over positions ignores it
    enc.bf16_convs = False  # float32 on every CPU (test_bf16_convs_... turns it on)
    return enc


@pytest.mark.parametrize("layout", [torch.channels_last, torch.contiguous_format])
def test_spatial_softmax_is_the_plain_formula(layout):
    pool = encoder().pool
    maps = torch.randn(5, 32, 32, 32).contiguous(memory_format=layout).requires_grad_()
    fast = pool(maps)
    plain = plain_spatial_softmax(pool, maps)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-6)
    grads = torch.autograd.grad(fast.square().sum(), (maps, pool.keypoints.weight, pool.log_temperature))
    plain_grads = torch.autograd.grad(
        plain.square().sum(), (maps, pool.keypoints.weight, pool.log_temperature)
    )
    for a, b in zip(grads, plain_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("kind", ["conv", "resnet18"])
def test_chunks_change_no_result(kind):
    enc = encoder(kind)
    # the largest activation of a chunk stays within CHUNK_BYTES: 32 conv frames of 64x64
    assert enc.chunk_frames == {"conv": 32, "resnet18": 16}[kind]
    assert 4 * 32 * 32 * 32 * enc.chunk_frames <= CHUNK_BYTES * (2 if kind == "resnet18" else 1)
    frames = torch.randint(0, 256, (2 * enc.chunk_frames + 3, 64, 64, 3), dtype=torch.uint8)
    chunked = enc(frames)
    grads = torch.autograd.grad(chunked.square().sum(), list(enc.parameters()), allow_unused=True)
    whole = enc._encode(frames)
    whole_grads = torch.autograd.grad(whole.square().sum(), list(enc.parameters()), allow_unused=True)
    torch.testing.assert_close(chunked, whole, rtol=1e-5, atol=1e-6)  # each frame on its own
    names = [name for name, _ in enc.named_parameters()]
    for name, a, b in zip(names, grads, whole_grads, strict=True):
        assert (a is None) == (b is None), name
        if a is not None:
            assert (a - b).norm() <= 1e-4 * b.norm(), name  # the batch sums in another order


def test_bf16_convs_only_where_gradients_flow():
    """Training passes run the convs in bfloat16 (where the CPU has it natively), with
    GroupNorm and the read-out in float32; predictions and validation (no grad) stay float32."""
    enc = encoder()
    frames = torch.randint(0, 256, (8, 64, 64, 3), dtype=torch.uint8)
    plain = enc(frames)
    with torch.no_grad():
        enc.bf16_convs = True
        assert torch.equal(enc(frames), plain)  # no grad: float32 as before
    mixed = enc(frames)
    assert mixed.dtype == torch.float32 and not torch.equal(mixed, plain)
    torch.testing.assert_close(mixed, plain, rtol=0, atol=3e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert enc.trunk[1](torch.randn(2, 32, 4, 4, dtype=torch.bfloat16)).dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the first conv sees the pixels in float32
        assert enc.trunk[0](torch.randn(2, 3, 8, 8)).dtype == torch.float32
        assert enc.trunk[3](torch.randn(2, 32, 8, 8)).dtype == torch.bfloat16
