"""Episode metrics: Final Coverage and AUC of coverage over steps (docs/metrics.md).

A coverage curve is ``c[0..T]``: ``c[0]`` after the start frame, ``c[t]`` after step ``t``.
AUC is the trapezoidal area under ``c`` over steps ``0..T`` divided by ``T`` (the step budget),
so it lies in [0, 1] and equals the final coverage only if the agent saw everything at once.
An episode that ended before the budget is padded with its last value.
"""

from __future__ import annotations

import numpy as np


def padded_curve(curve, budget: int) -> np.ndarray:
    """``(budget + 1,)`` float64: ``curve`` padded with its last value (or cut) to the budget."""
    c = np.asarray(curve, dtype=np.float64)
    if len(c) == 0:
        return np.zeros(budget + 1)
    if len(c) < budget + 1:
        c = np.concatenate([c, np.full(budget + 1 - len(c), c[-1])])
    return c[: budget + 1]


def final_coverage(curve, budget: int) -> float:
    return float(padded_curve(curve, budget)[-1])


def coverage_auc(curve, budget: int) -> float:
    """Trapezoidal AUC over steps ``0..budget``, normalised by ``budget``: in [0, 1]."""
    c = padded_curve(curve, budget)
    if budget <= 0:
        return float(c[-1])
    return float(np.sum(0.5 * (c[1:] + c[:-1])) / budget)
