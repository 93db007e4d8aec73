"""Attention U-Net building blocks (Oktay et al. 2018): double convolution, down / up blocks and
the additive attention gate that weighs skip features by the decoder's coarser signal."""

from __future__ import annotations

import torch
from torch import nn


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    # Group norm behaves the same in train and eval mode and with tiny batches.
    groups = max(1, min(8, channels // 4))
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class ConvBlock(nn.Module):
    """Two 3x3 convolutions with normalisation and ReLU: ``(B, c_in, H, W) -> (B, c_out, H, W)``."""

    def __init__(self, c_in: int, c_out: int, norm: str = "batch"):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), _norm(norm, c_out), nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), _norm(norm, c_out), nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Down(nn.Module):
    """2x2 max-pool then :class:`ConvBlock`: ``(B, c_in, H, W) -> (B, c_out, H/2, W/2)``."""

    def __init__(self, c_in: int, c_out: int, norm: str = "batch"):
        super().__init__()
        self.pool = nn.MaxPool2d(2)
        self.conv = ConvBlock(c_in, c_out, norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pool(x))


class AttentionGate(nn.Module):
    """Additive attention: ``x * sigmoid(psi(relu(W_g g + W_x x)))``.

    ``g`` (gating, from the decoder) and ``x`` (skip, from the encoder) have the same spatial size
    ``(H, W)``; returns ``x`` re-weighted, ``(B, c_x, H, W)``.
    """

    def __init__(self, c_g: int, c_x: int, c_mid: int, norm: str = "batch"):
        super().__init__()
        self.w_g = nn.Sequential(nn.Conv2d(c_g, c_mid, 1, bias=False), _norm(norm, c_mid))
        self.w_x = nn.Sequential(nn.Conv2d(c_x, c_mid, 1, bias=False), _norm(norm, c_mid))
        self.psi = nn.Sequential(nn.Conv2d(c_mid, 1, 1), nn.Sigmoid())

    def forward(self, g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        a = torch.relu(self.w_g(g) + self.w_x(x))
        return x * self.psi(a)


class Up(nn.Module):
    """Up-sampling block with attention gate.

    ``(B, c_in, H, W)`` decoder features and ``(B, c_skip, 2H, 2W)`` encoder skip features ->
    ``(B, c_out, 2H, 2W)``: nearest up-sampling and a 3x3 convolution to ``c_out``, the gated skip
    concatenated, then :class:`ConvBlock`.
    """

    def __init__(self, c_in: int, c_skip: int, c_out: int, norm: str = "batch"):
        super().__init__()
        self.up = nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"),
                                nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), _norm(norm, c_out),
                                nn.ReLU(inplace=True))
        self.gate = AttentionGate(c_out, c_skip, max(1, c_skip // 2), norm)
        self.conv = ConvBlock(c_out + c_skip, c_out, norm)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        g = self.up(x)
        return self.conv(torch.cat([self.gate(g, skip), g], dim=1))
