"""The next-best-path model: configs and presets, the Attention U-Net with its two heads, the
uncertainty-weighted loss, checkpoints."""

from nbp.model.checkpoint import default_device, load_checkpoint, read_checkpoint, save_checkpoint
from nbp.model.config import ModelConfig, TrainConfig, preset
from nbp.model.loss import UncertaintyLoss
from nbp.model.network import NbpNet

__all__ = ["ModelConfig", "TrainConfig", "preset", "NbpNet", "UncertaintyLoss", "save_checkpoint",
           "load_checkpoint", "read_checkpoint", "default_device"]
