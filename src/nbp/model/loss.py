"""The multi-task loss of Eq. 3 with learnable uncertainty weights (Kendall et al. 2018).

``L = 1 / (2 sigma_1^2) MSE + 1 / sigma_2^2 BCE + log sigma_1 + log sigma_2``, with
``s_i = log sigma_i`` learned (initialised at 0, i.e. sigma = 1). The MSE is taken only over the
value-map cells that carry a label; the BCE over every obstacle-map cell.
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
    ``sigma1``, ``sigma2``. A batch without any value label contributes MSE 0. ``obstacle_weight``
    (optional, shaped like the obstacle target): per-cell weights, the BCE is then their weighted mean.
    """

    def __init__(self):
        super().__init__()
        self.log_sigma1 = nn.Parameter(torch.zeros(()))
        self.log_sigma2 = nn.Parameter(torch.zeros(()))

    def forward(self, value, obstacle_logits, value_target, value_mask, obstacle_target, obstacle_weight=None):
        mask = value_mask.to(value.dtype)
        n = mask.sum()
        mse = ((value - value_target) ** 2 * mask).sum() / n.clamp(min=1.0)
        logits = obstacle_logits.reshape(obstacle_target.shape)
        if obstacle_weight is None:
            bce = F.binary_cross_entropy_with_logits(logits, obstacle_target.to(logits.dtype))
        else:
            w = obstacle_weight.reshape(obstacle_target.shape).to(logits.dtype)
            bce = (F.binary_cross_entropy_with_logits(logits, obstacle_target.to(logits.dtype), reduction="none")
                   * w).sum() / w.sum().clamp(min=1e-12)
        s1, s2 = self.log_sigma1, self.log_sigma2
        total = 0.5 * torch.exp(-2 * s1) * mse + torch.exp(-2 * s2) * bce + s1 + s2
        parts = {"mse": float(mse.detach()), "bce": float(bce.detach()), "sigma1": float(torch.exp(s1).detach()),
                 "sigma2": float(torch.exp(s2).detach()), "n_labels": int(n.detach())}
        return total, parts
