"""The obstacle threshold of a trained model, calibrated on the validation samples of its run's
replay memory (stored in every checkpoint's meta by the training loop)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from nbp.errors import NbpError
from nbp.model.planning import calibrate_threshold


def validation_threshold(model, memory_root: str | Path, max_samples: int = 600, metric: str = "iou",
                         batch: int = 32) -> tuple[float, list[dict]]:
    """Calibrate the obstacle threshold of ``model`` on the validation samples of the replay memory
    at ``memory_root`` (``<run>/memory``, read only): the threshold of best ``metric`` (IoU or F1
    of the predicted clear cells against the free cells of the labels), with the table of
    :func:`nbp.model.planning.calibrate_threshold`. Uses at most ``max_samples`` samples."""
    root = Path(memory_root)
    try:
        index = json.loads((root / "index.json").read_text())
    except (OSError, ValueError) as exc:
        raise NbpError(f"no readable replay memory at {root}: {exc}") from None
    rows = [(k, int(r)) for k, v in sorted(index.get("val", {}).items()) for r in v][:max_samples]
    if not rows:
        raise NbpError(f"replay memory {root} holds no validation samples")
    size = model.cfg.obstacle_size
    device = next(model.parameters()).device
    probs, labels = [], []
    by_shard: dict[str, list[int]] = {}
    for name, r in rows:
        by_shard.setdefault(name, []).append(r)
    for name, rs in by_shard.items():
        try:
            with np.load(root / "shards" / f"{name}.npz") as d:
                x, ob = d["inputs"][rs], d["obstacle"][rs]
        except Exception as exc:
            raise NbpError(f"replay shard {name} is unreadable: {exc}") from None
        if x.shape[1:] != (model.cfg.in_channels, model.cfg.input_size, model.cfg.input_size):
            raise NbpError(f"replay memory {root} holds samples of another model size {x.shape[1:]}")
        labels.append(np.unpackbits(ob, axis=1, count=size * size).reshape(-1, size, size).astype(bool))
        for i in range(0, len(x), batch):
            with torch.no_grad():
                _, p = model.predict(torch.from_numpy(x[i:i + batch].astype(np.float32)).to(device))
            probs.append(p.float().cpu().numpy())
    return calibrate_threshold(np.concatenate(probs), np.concatenate(labels), metric=metric)
