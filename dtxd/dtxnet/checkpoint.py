"""DTXNET checkpoints: the weights with everything needed to use and to reproduce them."""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from dtxd.dtxnet.data import Normalisation
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, TrainResult
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.versions import versions

FORMAT = "dtxd-dtxnet"
VERSION = 1
REQUIRED = ("format", "version", "model_config", "state_dict", "normalisation", "calibration", "train_config")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the path and the problem."""


def save(
    path: Path,
    result: TrainResult,
    train_config: TrainConfig,
    normalisation: Normalisation,
    calibration: SoundCalibration,
    image_config: ImageConfig,
    datasets: list[dict],
    *,
    control_rate: float | None = None,
) -> str:
    """Write the checkpoint; returns the SHA-256 of the file. `control_rate`: Hz of the runs trained on."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": FORMAT,
            "version": VERSION,
            "model_config": result.model.config.as_dict(),
            "state_dict": result.model.state_dict(),
            "train_config": asdict(train_config),
            "normalisation": normalisation.as_dict(),
            "calibration": calibration.as_dict(),
            "image_config": asdict(image_config),
            "control_rate": control_rate,
            "datasets": datasets,
            "seed": train_config.seed,
            "best_epoch": result.best_epoch,
            "best_val_L_o": result.best_val_L_o,
            "history": result.history_dicts(),
            "versions": versions(),
        },
        path,
    )
    return file_hash(path)


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _check_finite(path: Path, state_dict: object) -> None:
    """Refuse NaN or infinite weights: a model with them predicts NaN, and NaN commands nothing."""
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"{path}: state_dict is not a mapping of parameter names to tensors")
    for name, value in state_dict.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            bad = ~torch.isfinite(value)
            if bad.any():
                first = value.flatten()[bad.flatten()][0].item()
                raise CheckpointError(
                    f"{path}: parameter {name} holds non-finite weights ({int(bad.sum())} of {value.numel()}, "
                    f"e.g. {first}); the checkpoint is damaged or its training diverged"
                )


class Checkpoint:
    """A loaded checkpoint: the model in eval mode, its normalisation and calibrations."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise CheckpointError(f"no checkpoint at {self.path}")
        try:
            data = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"{self.path} is not a readable checkpoint: {exc}") from exc
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CheckpointError(f"{self.path} is not a DTXNET checkpoint")
        if data["version"] != VERSION:
            raise CheckpointError(f"{self.path} has checkpoint version {data['version']}, this dtxd reads {VERSION}")
        missing = [k for k in REQUIRED if k not in data]
        if missing:
            raise CheckpointError(f"{self.path} lacks {', '.join(missing)}")
        self.data = data
        _check_finite(self.path, data["state_dict"])
        try:
            self.model = DTXNet(DTXNetConfig(**data["model_config"]))
            self.model.load_state_dict(data["state_dict"])
        except (TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{self.path}: the weights do not fit the model it names: {exc}") from exc
        self.model.eval()
        try:
            self.normalisation = Normalisation.from_dict(data["normalisation"])
            self.calibration = SoundCalibration(**data["calibration"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{self.path}: bad normalisation or calibration: {exc}") from exc
        norm = self.normalisation
        if norm.mean.shape != norm.std.shape or not (np.isfinite(norm.mean).all() and np.isfinite(norm.std).all()):
            raise CheckpointError(f"{self.path}: the joint normalisation is not finite: {data['normalisation']}")
        if not (norm.std > 0).all():
            raise CheckpointError(f"{self.path}: the joint normalisation has a std <= 0: {data['normalisation']}")
        image = data.get("image_config", {})
        self.image_config = ImageConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in image.items()})
        self.train_config = TrainConfig(**data["train_config"])
        rate = data.get("control_rate")
        if rate is not None and not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise CheckpointError(f"{self.path}: control_rate must be a positive number of Hz, got {rate!r}")
        self.control_rate = None if rate is None else float(rate)  # None: saved before dtxd stored it

    @property
    def type(self) -> str:
        return self.model.config.type
