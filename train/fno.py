"""FNO1d and FNO2d in the original style (Li et al. 2021): lifting, Fourier layers of
spectral convolution + pointwise linear, GELU between layers (the authors' code; the
paper says ReLU), a 128-wide projection head, grid coordinates appended inside forward,
FNO2d zero-padded by `padding` (non-periodic domains)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from train.spectral import SpectralConv1d, SpectralConv2d


class FNO1d(nn.Module):
    """[B, n, C_in] -> [B, n, C_out]; a grid channel on [0, 1] is appended."""

    def __init__(self, in_channels: int, out_channels: int, modes: int = 16, width: int = 64,
                 layers: int = 4, head: int = 128):
        super().__init__()
        self.lift = nn.Linear(in_channels + 1, width)
        self.spectral = nn.ModuleList(SpectralConv1d(width, width, modes) for _ in range(layers))
        self.pointwise = nn.ModuleList(nn.Conv1d(width, width, 1) for _ in range(layers))
        self.head = nn.Sequential(nn.Linear(width, head), nn.GELU(), nn.Linear(head, out_channels))

    def forward(self, x):
        b, n, _ = x.shape
        grid = torch.linspace(0, 1, n, dtype=x.dtype, device=x.device).reshape(1, n, 1).expand(b, n, 1)
        # channels last throughout, the nodes of all instances as the rows of one matrix [B n, C]:
        # the pointwise Conv1d(k=1) and the linear layers as a GEMM with its bias (one ONNX Gemm),
        # because onnxruntime's broadcasting Add (and Add + Gelu fused) costs per row of C
        lift, head, project = self.lift, self.head[0], self.head[2]
        # explicit sizes, never -1: a rank's empty batch (DDP) has no size to infer
        width, c_in = lift.out_features, lift.in_features
        h = F.linear(torch.cat([x, grid], dim=-1).reshape(b * n, c_in), lift.weight, lift.bias)
        for i, (spec, point) in enumerate(zip(self.spectral, self.pointwise)):
            weight_t = point.weight_t if hasattr(point, "weight_t") else point.weight[:, :, 0].T
            h = spec.forward_channels_last(h.reshape(b, n, width)).reshape(b * n, width) + torch.addmm(point.bias, h, weight_t)
            if i < len(self.spectral) - 1:
                h = F.gelu(h)
        h = F.gelu(F.linear(h, head.weight, head.bias))
        return F.linear(h, project.weight, project.bias).reshape(b, n, project.out_features)

    def freeze_for_export(self) -> None:
        """Hold the weights in the layout the forward pass multiplies by, as named buffers
        (`spectral.i.block`, `pointwise.i.weight_t`): the ONNX graph then has one named
        constant per product and rebuilds nothing at run time."""
        for spec, point in zip(self.spectral, self.pointwise):
            spec.freeze_block_weight()
            point.register_buffer("weight_t", point.weight[:, :, 0].T.detach().clone())


class FNO2d(nn.Module):
    """[B, n1, n2, C_in] -> [B, n1, n2, C_out]; two grid channels on [0, 1]^2 are appended."""

    def __init__(self, in_channels: int, out_channels: int, modes1: int = 12, modes2: int = 12,
                 width: int = 32, layers: int = 4, head: int = 128, padding: int = 9):
        super().__init__()
        self.padding = padding
        self.lift = nn.Linear(in_channels + 2, width)
        self.spectral = nn.ModuleList(SpectralConv2d(width, width, modes1, modes2) for _ in range(layers))
        self.pointwise = nn.ModuleList(nn.Conv2d(width, width, 1) for _ in range(layers))
        self.head = nn.Sequential(nn.Linear(width, head), nn.GELU(), nn.Linear(head, out_channels))

    def forward(self, x):
        b, n1, n2, _ = x.shape
        g1 = torch.linspace(0, 1, n1, dtype=x.dtype, device=x.device).reshape(1, n1, 1, 1).expand(b, n1, n2, 1)
        g2 = torch.linspace(0, 1, n2, dtype=x.dtype, device=x.device).reshape(1, 1, n2, 1).expand(b, n1, n2, 1)
        h = self.lift(torch.cat([x, g1, g2], dim=-1)).permute(0, 3, 1, 2)
        if self.padding:
            h = F.pad(h, [0, self.padding, 0, self.padding])
        for i, (spec, point) in enumerate(zip(self.spectral, self.pointwise)):
            h = spec(h) + point(h)
            if i < len(self.spectral) - 1:
                h = F.gelu(h)
        if self.padding:
            h = h[..., :n1, :n2]
        return self.head(h.permute(0, 2, 3, 1))
