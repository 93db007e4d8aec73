"""Saving and loading model checkpoints.

A checkpoint is one ``torch.save`` file holding only plain types and tensors, so that it loads
with ``torch.load(..., weights_only=True)``::

    {"format": "nbp-checkpoint", "version": 1, "preset": str, "model_config": dict,
     "state_dict": {name: tensor}, "loss_state": {name: tensor} (may be empty), "meta": dict}

Every failure (missing file, unreadable or foreign file, another preset than asked, a config
that does not match the weights) raises :class:`nbp.errors.NbpError` with a one-line message.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from nbp.errors import NbpError
from nbp.io import atomic_write_torch
from nbp.model.config import ModelConfig
from nbp.model.network import NbpNet
from nbp.scenes.generator.params import LEVELS

FORMAT = "nbp-checkpoint"
VERSION = 1

#: The checkpoints shipped with the package: ``<prefix>_<level>.pt`` of each family, each with its
#: config and log beside it.
CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
#: Checkpoint family (a learned policy's ``checkpoint_family``) -> (file prefix of its shipped
#: checkpoints, the model preset that trains one). The NBP policies take ``nbp``; ``macarons`` needs a
#: model trained on its self-supervised labels, ``scone`` one with a surface-occupancy head (each
#: ships a Simple one).
FAMILIES = {"nbp": ("nbp_cpu", "cpu"), "macarons": ("macarons_cpu", "macarons"), "scone": ("scone_cpu", "scone")}


def _family(family: str) -> tuple[str, str]:
    if family not in FAMILIES:
        raise NbpError(f"unknown checkpoint family {family!r} (choose from {', '.join(FAMILIES)})")
    return FAMILIES[family]


def shipped_checkpoint(level: str | None, fallback: bool = True, family: str = "nbp") -> Path | None:
    """The shipped checkpoint of ``family`` trained on ``level``'s maps (``simple``, ``normal``,
    ``hard``, ``insane``). For a level without one, when ``fallback``: that of the nearest easier level
    that has one (Insane takes the Hard model: the curriculum's order), else the Simple one's path
    (for ``None``, scenes of no known level, too; it may not exist: see :func:`missing_checkpoint`);
    without ``fallback``, ``None``."""
    prefix = _family(family)[0]
    path = CHECKPOINTS / f"{prefix}_{level}.pt"
    if level and path.is_file():
        return path
    if not fallback:
        return None
    easier = LEVELS[:LEVELS.index(level)] if level in LEVELS else ()
    for lower in reversed(easier):
        if (CHECKPOINTS / f"{prefix}_{lower}.pt").is_file():
            return CHECKPOINTS / f"{prefix}_{lower}.pt"
    return CHECKPOINTS / f"{prefix}_simple.pt"


def stand_in_note(level: str, path: str | Path) -> str:
    """The line that says ``level`` ships no checkpoint and its learned policies take ``path``, the
    nearest easier level's (:func:`shipped_checkpoint`)."""
    return (f"note: no checkpoint is shipped for level {level}: the learned policies use {Path(path).name}, the "
            "nearest easier level's")


def shipped_family(path: str | Path) -> tuple[str, str] | None:
    """``(family, level)`` of a shipped checkpoint's file ``path``; ``None`` for any other file."""
    p = Path(path)
    if p.suffix != ".pt" or p.parent.resolve() != Path(CHECKPOINTS).resolve():
        return None
    for family, (prefix, _) in FAMILIES.items():
        if p.stem.startswith(prefix + "_"):
            return family, p.stem[len(prefix) + 1:]
    return None


def missing_checkpoint(family: str, level: str | None = None) -> NbpError:
    """The one-line error of a policy whose family ships no checkpoint (for ``level``): how to train one."""
    preset = _family(family)[1]
    where = f" for level {level}" if level else ""
    return NbpError(f"no {family} checkpoint is shipped{where}: train one with `nbp train --model-preset {preset} "
                    f"--level {level or 'simple'} --out runs/{family}` and pass --checkpoint runs/{family}/final.pt")


def policy_checkpoint(checkpoint: str | Path | None, family: str = "nbp") -> Path:
    """The file a learned policy of ``family`` loads: ``checkpoint``, or without one the shipped
    Simple checkpoint of ``family``; a one-line error when that is not there (for a family other
    than ``nbp``, :func:`missing_checkpoint`: how to train one)."""
    if checkpoint:
        return Path(checkpoint)
    path = shipped_checkpoint(None, family=family)
    if not path.exists():
        if family != "nbp":
            raise missing_checkpoint(family)
        raise NbpError(f"no checkpoint given and no shipped checkpoint at {path}: pass --checkpoint")
    return path


def family_checkpoint(family: str, checkpoint: str | Path | None) -> str:
    """The checkpoint a learned policy of ``family`` runs with when a run gives ``checkpoint``
    (``nbp evaluate``'s: ``--checkpoint``, or the level's shipped one of another family, or
    ``None``): a file of the user's as it is; a shipped one, or none, stands for its level: the
    shipped one of ``family`` for that level (:func:`shipped_checkpoint`: the nearest easier level's for a
    level without its own).
    :func:`missing_checkpoint` when ``family`` ships none."""
    shipped = shipped_family(checkpoint) if checkpoint else None
    if checkpoint and shipped is None:
        return str(checkpoint)
    if shipped is not None and shipped[0] == family:
        return str(checkpoint)
    level = shipped[1] if shipped else None
    path = shipped_checkpoint(level, family=family)
    if not path.is_file():
        raise missing_checkpoint(family, level)
    return str(path)


def default_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: torch.device | str | None) -> torch.device:
    """``device`` as a torch device (``None``: :func:`default_device`); a one-line error for a name
    torch does not know or a CUDA device this machine does not have."""
    if device is None:
        return default_device()
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise NbpError(f"unknown torch device {device!r} (e.g. cpu, cuda, cuda:1)") from None
    if dev.type not in ("cpu", "cuda"):  # the code is run and tested on these two only
        raise NbpError(f"device {device!r}: nbp runs on cpu or cuda (e.g. cuda:0), not {dev.type}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise NbpError(f"device {device!r}: CUDA is not available on this machine (use cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise NbpError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev


def save_checkpoint(path: str | Path, model: NbpNet, loss: torch.nn.Module | None = None,
                    meta: dict | None = None) -> None:
    """Write ``model`` (and the loss's learnable weights) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT, "version": VERSION, "preset": model.cfg.preset, "model_config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "loss_state": {} if loss is None else {k: v.detach().cpu() for k, v in loss.state_dict().items()},
        "meta": dict(meta or {}),
    }
    atomic_write_torch(path, payload)  # a full disk: one line naming the file, no temporary left


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dictionary (validated format), loaded on the CPU with ``weights_only=True``."""
    path = Path(path)
    if path.is_dir():
        raise NbpError(f"checkpoint {path} is a folder, not a file")
    if not path.is_file():
        raise NbpError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, unsafe pickle...
        text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", str(exc)).strip()  # torch marks words with terminal escapes
        msg = text.splitlines()[0] if text else type(exc).__name__
        if msg.startswith("Weights only load failed"):  # not torch's advice to load it unsafely
            msg = "it holds Python objects besides tensors and plain types, which are never unpickled"
        if len(msg) > 120:
            msg = msg[:117] + "..."
        raise NbpError(f"checkpoint {path} is truncated, corrupt or not an nbp checkpoint (torch.load: "
                       f"{type(exc).__name__}: {msg})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise NbpError(f"{path} is not an nbp checkpoint")
    if payload.get("version") != VERSION:
        raise NbpError(f"checkpoint {path} has format version {payload.get('version')}, expected {VERSION}")
    for key in ("preset", "model_config", "state_dict"):
        if key not in payload:
            raise NbpError(f"checkpoint {path} lacks {key!r}")
    return payload


def load_checkpoint(path: str | Path, preset: str | None = None, config: ModelConfig | None = None,
                    device: torch.device | str | None = None) -> tuple[NbpNet, dict]:
    """Load a model in eval mode on ``device`` (default: CUDA when present).

    ``preset``: refuse a checkpoint of another preset. ``config``: build this config instead of
    the stored one (an error if the weights do not fit it). Returns ``(model, payload)``.
    """
    payload = read_checkpoint(path)
    if preset is not None and payload["preset"] != preset:
        raise NbpError(f"checkpoint {path} is of preset {payload['preset']!r}, not {preset!r}")
    try:
        cfg = config or ModelConfig.from_dict(payload["model_config"])
    except (TypeError, ValueError) as exc:
        raise NbpError(f"checkpoint {path} has a bad model config: {exc}") from None
    model = NbpNet(cfg)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise NbpError(f"checkpoint {path} does not fit the model config ({first[:160]})") from None
    model.to(resolve_device(device)).eval()
    return model, payload
