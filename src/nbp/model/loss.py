"""The multi-task loss of Eq. 3 with learnable uncertainty weights (Kendall et al. 2018).

``L = 1 / (2 sigma_1^2) (MSE + lambda C) + 1 / sigma_2^2 BCE + log sigma_1 + log sigma_2``, with
``s_i = log sigma_i`` learned (initialised at 0, i.e. sigma = 1). The MSE is taken only over the
value-map cells that carry a label; the BCE over every obstacle-map cell.

``C`` is our addition (``lambda = heading_contrast``, 0 = the paper's loss): the MSE of the values
minus their mean over headings, at the cells labelled for every heading. The oracle's labels of one
cell differ between headings by ~0.25 label units against ~9 between cells, so the plain MSE is
blind to the heading: a model trained on it alone ranks a cell's headings at chance
(docs/experiments.md, "Heading contrast"), and the paper's rule, which takes the headings from the
value map, looks the same way at every point.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class UncertaintyLoss(nn.Module):
    """``forward(value, obstacle_logits, value_target, value_mask, obstacle_target)``.

    Shapes: ``value`` / ``value_target`` / ``value_mask`` ``(B, N_c, V, V)`` (mask bool or 0/1),
    ``obstacle_logits`` / ``obstacle_target`` ``(B, 1, O, O)`` or ``(B, O, O)`` (target 0/1).
    Returns ``(total, parts)`` where ``parts`` holds detached floats ``mse``, ``bce``,
    ``sigma1``, ``sigma2``, ``contrast``. A batch without any value label contributes MSE 0.
    ``obstacle_weight`` (optional, shaped like the obstacle target): per-cell weights, the BCE is then
    their weighted mean. ``heading_contrast``: the weight ``lambda`` of the heading-contrast term.
    """

    def __init__(self, heading_contrast: float = 0.0):
        super().__init__()
        self.heading_contrast = float(heading_contrast)
        self.log_sigma1 = nn.Parameter(torch.zeros(()))
        self.log_sigma2 = nn.Parameter(torch.zeros(()))

    def forward(self, value, obstacle_logits, value_target, value_mask, obstacle_target, obstacle_weight=None):
        mask = value_mask.to(value.dtype)
        n = mask.sum()
        mse = ((value - value_target) ** 2 * mask).sum() / n.clamp(min=1.0)
        contrast = heading_contrast_mse(value, value_target, value_mask)
        logits = obstacle_logits.reshape(obstacle_target.shape)
        if obstacle_weight is None:
            bce = F.binary_cross_entropy_with_logits(logits, obstacle_target.to(logits.dtype))
        else:
            w = obstacle_weight.reshape(obstacle_target.shape).to(logits.dtype)
            bce = (F.binary_cross_entropy_with_logits(logits, obstacle_target.to(logits.dtype), reduction="none")
                   * w).sum() / w.sum().clamp(min=1e-12)
        s1, s2 = self.log_sigma1, self.log_sigma2
        value_loss = mse + self.heading_contrast * contrast if self.heading_contrast else mse
        total = 0.5 * torch.exp(-2 * s1) * value_loss + torch.exp(-2 * s2) * bce + s1 + s2
        parts = {"mse": float(mse.detach()), "bce": float(bce.detach()), "sigma1": float(torch.exp(s1).detach()),
                 "sigma2": float(torch.exp(s2).detach()), "n_labels": int(n.detach()),
                 "contrast": float(contrast.detach())}
        return total, parts


def heading_contrast_mse(value: torch.Tensor, value_target: torch.Tensor, value_mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error of ``value - mean over headings`` against the same of the target, over the
    cells of ``value_mask`` labelled for every heading (``(B, N_c, V, V)`` each; dim 1 = heading);
    0 where there is none (e.g. the ``paths`` labels, one heading a cell)."""
    full = value_mask.bool().all(dim=1, keepdim=True).to(value.dtype)  # (B, 1, V, V)
    d = (value - value.mean(dim=1, keepdim=True)) - (value_target - value_target.mean(dim=1, keepdim=True))
    return (d ** 2 * full).sum() / (full.sum() * value.shape[1]).clamp(min=1.0)
