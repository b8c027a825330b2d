"""The shipped 3+ checkpoint, and variants of it saved with other settings."""

from __future__ import annotations

from pathlib import Path

from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.train import TrainResult
from dtxd.perception.image import ImageConfig

SHIPPED = Path(__file__).parents[2] / "models" / "dtxnet-3+.pt"


def variant(folder: Path, image: ImageConfig | None = None, control_rate: float | None = None) -> Path:
    """The shipped 3+ saved again, with another image config and a control rate."""
    ck = Checkpoint(SHIPPED)
    result = TrainResult(ck.model, ck.data["best_epoch"], ck.data["best_val_L_o"])
    path = folder / "dtxnet-3+.pt"
    image = image or ck.image_config
    args = (ck.train_config, ck.normalisation, ck.calibration, image, ck.data["datasets"])
    checkpoint.save(path, result, *args, control_rate=control_rate)
    return path
