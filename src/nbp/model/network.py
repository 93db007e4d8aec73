"""The two-headed next-best-path network of section 4.2.

One Attention U-Net encoder over the mapping-progress images, a coverage-gain decoder giving the
value map (linear output, one channel per heading) and an obstacle decoder giving the obstacle
map (a sigmoid is applied by :meth:`NbpNet.predict`; :meth:`NbpNet.forward` returns logits so
that the loss can use the numerically stable BCE-with-logits).
"""

from __future__ import annotations

import torch
from torch import nn

from nbp.model.blocks import ConvBlock, Down, Up
from nbp.model.config import ModelConfig


class NbpNet(nn.Module):
    """``forward(x)``: ``x`` ``(B, K+1, S, S)`` raw point / visit counts (S = ``input_size``) ->
    ``(value (B, N_c, V, V) in label units, obstacle logits (B, 1, O, O))`` with V =
    ``value_size``, O = ``obstacle_size``, N_c = ``value_channels`` (``n_headings``; for a
    surface-occupancy head, ``surface_slices``). Row = world Z, column = world X, centred on the
    agent, the same ``extent`` square for every map."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        ch = list(cfg.channels)
        self.inc = ConvBlock(cfg.in_channels, ch[0], cfg.norm)
        self.downs = nn.ModuleList(Down(ch[i], ch[i + 1], cfg.norm) for i in range(len(ch) - 1))
        depth = len(ch) - 1
        # Decoder block i goes from level depth - i to depth - i - 1 (level 0 = full resolution).
        self.value_ups = nn.ModuleList(Up(ch[depth - i], ch[depth - i - 1], ch[depth - i - 1], cfg.norm)
                                       for i in range(cfg.value_ups))
        self.value_out = nn.Conv2d(ch[depth - cfg.value_ups], cfg.value_channels, 1)
        self.obstacle_ups = nn.ModuleList(Up(ch[depth - i], ch[depth - i - 1], ch[depth - i - 1], cfg.norm)
                                          for i in range(cfg.obstacle_ups))
        self.obstacle_out = nn.Conv2d(ch[depth - cfg.obstacle_ups], 1, 1)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Feature maps of every level, full resolution first; the last is the bottleneck
        ``(B, channels[-1], S / 2^depth, S / 2^depth)``."""
        if self.cfg.input_transform == "log1p":
            x = torch.log1p(x)
        feats = [self.inc(x)]
        for down in self.downs:
            feats.append(down(feats[-1]))
        return feats

    @staticmethod
    def _decode(feats: list[torch.Tensor], ups: nn.ModuleList) -> torch.Tensor:
        h = feats[-1]
        for i, up in enumerate(ups):
            h = up(h, feats[-2 - i])
        return h

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = self.encode(x)
        value = self.value_out(self._decode(feats, self.value_ups))
        obstacle = self.obstacle_out(self._decode(feats, self.obstacle_ups))
        return value, obstacle

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Eval-mode inference: ``(value (B, N_c, V, V), obstacle probability (B, O, O))``."""
        value, logits = self.forward(x)
        return value, torch.sigmoid(logits[:, 0])


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
