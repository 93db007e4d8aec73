"""Replace the obstacle threshold a shipped checkpoint's policies plan with, after choosing it on validation maps.

    python scripts/set_obstacle_threshold.py LEVEL THRESHOLD --source "how it was chosen" [--family nbp]

Rewrites ``src/nbp/checkpoints/<prefix>_<LEVEL>.pt`` with ``meta["obstacle_threshold"]`` = THRESHOLD and the
source in ``meta["obstacle_threshold_source"]``; the run's calibrated threshold stays in
``meta["calibrated_obstacle_threshold"]``. The weights and the rest of the meta are unchanged. For a
checkpoint being shipped from a run, ``ship_checkpoint.py --obstacle-threshold`` does the same.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ship_checkpoint import set_obstacle_threshold  # noqa: E402

from nbp.model.checkpoint import CHECKPOINTS, FAMILIES  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("level")
    p.add_argument("threshold", type=float)
    p.add_argument("--source", required=True, help="how the threshold was chosen (stored in the meta)")
    p.add_argument("--family", default="nbp", choices=sorted(FAMILIES), help="checkpoint family [default: nbp]")
    args = p.parse_args(argv)
    if not 0.0 <= args.threshold <= 1.0:
        p.error("THRESHOLD is a probability in [0, 1]")
    dest = CHECKPOINTS / f"{FAMILIES[args.family][0]}_{args.level}.pt"
    if not dest.is_file():
        p.error(f"no shipped checkpoint {dest.name}")
    payload = torch.load(dest, map_location="cpu", weights_only=True)
    before = payload["meta"].get("obstacle_threshold")
    set_obstacle_threshold(payload["meta"], args.threshold, args.source)
    torch.save(payload, dest)
    print(f"{dest.name}: obstacle threshold {before} -> {args.threshold}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
