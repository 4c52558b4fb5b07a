"""Spectral convolutions (the Fourier layers of an FNO) in real arithmetic.

A truncated DFT is written as matrix products with precomputed cos/sin bases and the
complex weights are stored as real tensors [2 (re, im), modes..., in, out].  This equals
the `torch.fft` formulation (tests check 1e-5 for odd and even sizes) and exports to
ONNX as plain MatMul: no DFT op, no complex tensors.

Forward real DFT along a length-n axis for modes k < K:
    Re X_k = sum_j x_j cos(2 pi k j / n),   Im X_k = -sum_j x_j sin(2 pi k j / n)
Inverse of a spectrum truncated to K modes (as irfft):
    x_j = (1/n) sum_k w_k (Re Z_k cos(2 pi k j / n) - Im Z_k sin(2 pi k j / n)),
    w_0 = 1, w_{n/2} = 1 (Nyquist, even n), w_k = 2 otherwise.
"""
from __future__ import annotations

import math

import torch
from torch import nn


def real_dft_bases(n: int, modes: int, dtype=torch.float32):
    """(cos, -sin) forward bases [n, K] and the inverse bases [K, n] with Hermitian weights."""
    if not 1 <= modes <= n // 2 + 1:
        raise ValueError(f"modes must be in 1..{n // 2 + 1} for size {n}, got {modes}")
    k = torch.arange(modes, dtype=torch.float64)
    j = torch.arange(n, dtype=torch.float64)
    ang = 2 * math.pi * torch.outer(j, k) / n  # [n, K]
    weight = torch.full((modes,), 2.0, dtype=torch.float64)
    weight[0] = 1.0
    if n % 2 == 0 and modes == n // 2 + 1:
        weight[-1] = 1.0
    inv = (weight / n)[:, None]
    return (torch.cos(ang).to(dtype), (-torch.sin(ang)).to(dtype),
            (inv * torch.cos(ang).T).to(dtype), (-inv * torch.sin(ang).T).to(dtype))


def full_dft_bases(n: int, modes: int, dtype=torch.float32):
    """Complex DFT along an axis for the 2*modes frequencies {0..m-1} and {n-m..n-1}:
    forward (cos, sin) [2m, n] with X = sum (cos - i sin) x, inverse (cos, sin)/n [n, 2m]."""
    if not 1 <= modes <= n // 2:
        raise ValueError(f"modes must be in 1..{n // 2} for size {n}, got {modes}")
    k = torch.cat([torch.arange(modes), torch.arange(n - modes, n)]).to(torch.float64)
    j = torch.arange(n, dtype=torch.float64)
    ang = 2 * math.pi * torch.outer(k, j) / n  # [2m, n]
    return (torch.cos(ang).to(dtype), torch.sin(ang).to(dtype),
            (torch.cos(ang).T / n).to(dtype), (torch.sin(ang).T / n).to(dtype))


def _init_weight(shape, in_channels, out_channels):
    scale = 1.0 / (in_channels * out_channels)
    return nn.Parameter(scale * torch.rand(*shape))


def _complex_mix(xr, xi, weight):
    """(xr + i xi) @ (wr + i wi) over channels, batched over modes: [M, B, I] x [M, I, O]."""
    wr, wi = weight[0], weight[1]
    return xr @ wr - xi @ wi, xr @ wi + xi @ wr


class SpectralConv1d(nn.Module):
    """x [B, C_in, n] -> [B, C_out, n], keeping the lowest `modes` Fourier modes."""

    def __init__(self, in_channels: int, out_channels: int, modes: int):
        super().__init__()
        self.in_channels, self.out_channels, self.modes = in_channels, out_channels, modes
        self.weight = _init_weight((2, modes, in_channels, out_channels), in_channels, out_channels)
        self._bases: dict = {}

    def bases(self, n, dtype, device):
        key = (n, dtype, device)
        if key not in self._bases:
            self._bases[key] = tuple(b.to(device) for b in real_dft_bases(n, self.modes, dtype))
        return self._bases[key]

    def stacked_bases(self, n, dtype, device):
        """Forward [2K, n] (rows: Re, then Im) and inverse [n, 2K] bases for channels-last data."""
        key = ("stacked", n, dtype, device)
        if key not in self._bases:
            fc, fs, ic, is_ = self.bases(n, dtype, device)
            self._bases[key] = (torch.cat([fc, fs], 1).T.contiguous(), torch.cat([ic, is_], 0).T.contiguous())
        return self._bases[key]

    def block_weight(self):
        """The complex weights as one real matrix per mode, [K, 2 C_in, 2 C_out]:
        [xr, xi] @ [[wr, wi], [-wi, wr]] = [Re, Im] of (xr + i xi)(wr + i wi)."""
        wr, wi = self.weight[0], self.weight[1]
        return torch.cat([torch.cat([wr, wi], -1), torch.cat([-wi, wr], -1)], 1)

    def freeze_block_weight(self) -> None:
        """For export: hold `block_weight()` as a buffer (`block`), so the ONNX graph has one
        named constant per layer instead of rebuilding it from `weight` with Concat/Neg."""
        self.register_buffer("block", self.block_weight().detach().clone())

    @staticmethod
    def weight_from_block(block):
        """Inverse of `block_weight` ([K, 2I, 2O] -> [2, K, I, O]); checks the block's structure."""
        i, o = block.shape[1] // 2, block.shape[2] // 2
        wr, wi = block[:, :i, :o], block[:, :i, o:]
        if not (torch.equal(block[:, i:, o:], wr) and torch.equal(block[:, i:, :o], -wi)):
            raise ValueError("not a complex block weight [[wr, wi], [-wi, wr]]")
        return torch.stack([wr, wi])

    def forward_channels_last(self, h):
        """h [B, n, C_in] -> [B, n, C_out]: the same operator as `forward` in three MatMuls and
        two small transposes (the layout the FNO1d keeps, so its ONNX graph stays short)."""
        b, n, c = h.shape
        k, o = self.modes, self.out_channels
        fwd, inv = self.stacked_bases(n, h.dtype, h.device)
        x = (fwd @ h).reshape(b, 2, k, c).permute(2, 0, 1, 3).reshape(k, b, 2 * c)  # [K, B, (Re, Im) C]
        block = self.block if hasattr(self, "block") else self.block_weight()
        z = (x @ block).reshape(k, b, 2, o).permute(1, 2, 0, 3).reshape(b, 2 * k, o)
        return inv @ z

    def forward(self, x):
        b, _, n = x.shape
        fc, fs, ic, is_ = self.bases(n, x.dtype, x.device)
        xr = (x @ fc).permute(2, 0, 1)  # [K, B, C]
        xi = (x @ fs).permute(2, 0, 1)
        zr, zi = _complex_mix(xr, xi, self.weight)  # [K, B, O]
        return zr.permute(1, 2, 0) @ ic + zi.permute(1, 2, 0) @ is_


class SpectralConv2d(nn.Module):
    """x [B, C_in, n1, n2] -> [B, C_out, n1, n2] with modes {0..m1-1, n1-m1..n1-1} x {0..m2-1}
    (the original FNO2d: two weight blocks along the first axis, a real DFT along the last)."""

    def __init__(self, in_channels: int, out_channels: int, modes1: int, modes2: int):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.modes1, self.modes2 = modes1, modes2
        self.weight = _init_weight((2, 2 * modes1 * modes2, in_channels, out_channels), in_channels, out_channels)
        self._bases: dict = {}

    def bases(self, n1, n2, dtype, device):
        key = (n1, n2, dtype, device)
        if key not in self._bases:
            real = real_dft_bases(n2, self.modes2, dtype)
            full = full_dft_bases(n1, self.modes1, dtype)
            self._bases[key] = tuple(b.to(device) for b in real + full)
        return self._bases[key]

    def forward(self, x):
        b, c, n1, n2 = x.shape
        fc2, fs2, ic2, is2, fc1, fs1, ic1, is1 = self.bases(n1, n2, x.dtype, x.device)
        ar, ai = x @ fc2, x @ fs2  # real DFT along n2: [B, C, n1, m2]
        # complex DFT along n1: (cos - i sin)(ar + i ai)
        yr = fc1 @ ar + fs1 @ ai  # [B, C, 2m1, m2]
        yi = fc1 @ ai - fs1 @ ar
        m = 2 * self.modes1 * self.modes2
        zr, zi = _complex_mix(yr.reshape(b, c, m).permute(2, 0, 1), yi.reshape(b, c, m).permute(2, 0, 1), self.weight)
        o = self.out_channels
        zr = zr.permute(1, 2, 0).reshape(b, o, 2 * self.modes1, self.modes2)
        zi = zi.permute(1, 2, 0).reshape(b, o, 2 * self.modes1, self.modes2)
        # inverse complex DFT along n1: (cos + i sin)(zr + i zi) / n1
        wr = ic1 @ zr - is1 @ zi  # [B, O, n1, m2]
        wi = ic1 @ zi + is1 @ zr
        return wr @ ic2 + wi @ is2  # inverse real DFT along n2
