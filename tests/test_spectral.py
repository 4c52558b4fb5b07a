"""The real-arithmetic spectral convolutions equal the torch.fft formulation."""
import pytest
import torch

from train.spectral import SpectralConv1d, SpectralConv2d


def fft_conv1d(layer, x):
    w = torch.complex(layer.weight[0], layer.weight[1])  # [K, I, O]
    x_ft = torch.fft.rfft(x.double())
    out = torch.zeros(x.shape[0], layer.out_channels, x.shape[-1] // 2 + 1, dtype=torch.complex128)
    out[..., : layer.modes] = torch.einsum("bik,kio->bok", x_ft[..., : layer.modes], w.to(torch.complex128))
    return torch.fft.irfft(out, n=x.shape[-1])


def fft_conv2d(layer, x):
    m1, m2 = layer.modes1, layer.modes2
    w = torch.complex(layer.weight[0], layer.weight[1]).to(torch.complex128)
    w = w.reshape(2 * m1, m2, layer.in_channels, layer.out_channels)
    n1, n2 = x.shape[-2:]
    x_ft = torch.fft.rfft2(x.double())
    out = torch.zeros(x.shape[0], layer.out_channels, n1, n2 // 2 + 1, dtype=torch.complex128)
    out[:, :, :m1, :m2] = torch.einsum("bixy,xyio->boxy", x_ft[:, :, :m1, :m2], w[:m1])
    out[:, :, -m1:, :m2] = torch.einsum("bixy,xyio->boxy", x_ft[:, :, -m1:, :m2], w[m1:])
    return torch.fft.irfft2(out, s=(n1, n2))


@pytest.mark.parametrize("n, modes", [(51, 16), (64, 16), (101, 16), (32, 17), (9, 5), (10, 6)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_spectral_conv1d_equals_fft(n, modes, channels_last):
    torch.manual_seed(n)
    layer = SpectralConv1d(5, 7, modes)
    layer.weight.data.normal_()
    x = torch.randn(3, 5, n)
    ours = layer.forward_channels_last(x.transpose(1, 2)).transpose(1, 2) if channels_last else layer(x)
    ref = fft_conv1d(layer, x)
    assert ours.shape == (3, 7, n)
    assert (ours.double() - ref).abs().max() / ref.abs().max() < 1e-5


def test_block_weight_round_trip_and_frozen_layer_agree():
    layer = SpectralConv1d(3, 4, 5)
    layer.weight.data.normal_()
    assert torch.equal(SpectralConv1d.weight_from_block(layer.block_weight()), layer.weight.data)
    x = torch.randn(2, 11, 3)
    live = layer.forward_channels_last(x)
    layer.freeze_block_weight()
    assert torch.equal(layer.forward_channels_last(x), live)
    with pytest.raises(ValueError, match="block"):
        SpectralConv1d.weight_from_block(torch.randn(5, 6, 8))


@pytest.mark.parametrize("n1, n2, m1, m2", [(51, 51, 12, 12), (110, 110, 12, 12), (61, 40, 8, 10), (24, 33, 12, 17), (9, 8, 3, 5)])
def test_spectral_conv2d_equals_fft(n1, n2, m1, m2):
    torch.manual_seed(n1 + n2)
    layer = SpectralConv2d(4, 3, m1, m2)
    layer.weight.data.normal_()
    x = torch.randn(2, 4, n1, n2)
    ours = layer(x)
    ref = fft_conv2d(layer, x)
    assert ours.shape == (2, 3, n1, n2)
    assert (ours.double() - ref).abs().max() / ref.abs().max() < 1e-5


def test_too_many_modes_refused():
    with pytest.raises(ValueError, match="modes"):
        SpectralConv1d(2, 2, 30)(torch.zeros(1, 2, 51))
    with pytest.raises(ValueError, match="modes"):
        SpectralConv2d(2, 2, 30, 4)(torch.zeros(1, 2, 51, 51))


def test_gradients_flow_to_real_weights():
    layer = SpectralConv2d(2, 2, 3, 3)
    layer(torch.randn(1, 2, 12, 12)).square().sum().backward()
    assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0
    assert not layer.weight.is_complex()
