"""The latent action model's conv stack computed as an unfold and a matrix product on the CPU."""

import pytest
import torch
import torch.nn.functional as F

from conla.models.blocks import Downsample, GridConv2d


@pytest.mark.parametrize(
    "kwargs", [dict(kernel_size=3, stride=2, padding=1), dict(kernel_size=3), dict(kernel_size=(2, 3))]
)
def test_grid_conv_matches_the_library_convolution(kwargs):
    torch.manual_seed(0)
    conv = GridConv2d(16, 24, **kwargs)
    x = torch.randn(3, 16, 8, 8, requires_grad=True)
    ours = conv(x)
    ref = F.conv2d(x, conv.weight, conv.bias, conv.stride, conv.padding)
    assert ours.shape == ref.shape
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(ref)
    got = torch.autograd.grad(ours, [x, conv.weight, conv.bias], grad)
    want = torch.autograd.grad(ref, [x, conv.weight, conv.bias], grad)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def test_downsample_keeps_the_conv2d_state_dict():
    """Exports written before the stack ran as a matrix product load into it, and the other way round."""
    stack = Downsample(32, 8, (2, 2))
    plain = torch.nn.Sequential(
        torch.nn.Conv2d(32, 32, 3, stride=2, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(32, 32, 3)
    )
    plain.load_state_dict(stack.state_dict())
    x = torch.randn(2, 32, 8, 8)
    torch.testing.assert_close(stack(x), plain(x), rtol=1e-5, atol=1e-5)
    assert stack(x).shape == (2, 32, 2, 2)
