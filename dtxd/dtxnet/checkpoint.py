"""DTXNET checkpoints: the weights with everything needed to use and to reproduce them."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import asdict
from pathlib import Path

import torch

from dtxd.dtxnet.data import Normalisation
from dtxd.dtxnet.model import DTXNet, DTXNetConfig
from dtxd.dtxnet.train import TrainConfig, TrainResult
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.settings import RANGES, ConfigError, checked, short_repr
from dtxd.versions import versions

FORMAT = "dtxd-dtxnet"
VERSION = 1
REQUIRED = ("format", "version", "model_config", "state_dict", "normalisation", "calibration", "train_config")
# Bounds of the model's sizes: a hidden size of 10**400 would otherwise reach torch's allocator.
MODEL_SIZES = {
    "joint_dim": (1, 64),
    "command_dim": (1, 16),
    "hidden": (1, 4096),
    "task_dim": (1, 16),
    "history": (1, 64),
}
NORM_BOUND = 1e6  # |mean| and std of a joint state (rad, rad/s, N m): beyond it, float32 and sense end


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


def one_line(exc: BaseException, limit: int = 300) -> str:
    """torch's message in one line (load_state_dict lists each key on a line of its own), shortened."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else f"{text[:limit]}..."


def _read(path: Path) -> dict:
    """The checkpoint's mapping, its format, version and required fields checked."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint: {one_line(exc)}") from exc
    fmt = data.get("format") if isinstance(data, dict) else None
    if not isinstance(fmt, str) or fmt != FORMAT:
        raise CheckpointError(f"{path} is not a DTXNET checkpoint (format {short_repr(fmt)}, expected {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}: it is not a whole DTXNET checkpoint")
    version = data["version"]
    if type(version) is not int or version != VERSION:  # True == 1, but it is no version
        raise CheckpointError(f"{path}: version is {short_repr(version)}, this dtxd reads checkpoint version {VERSION}")
    return data


def _real_in(value: object, lo: float, hi: float) -> bool:
    """Whether `value` is a real number (not a bool, not NaN) in [lo, hi]; a 400-digit int compares fine."""
    real = isinstance(value, int | float) and not isinstance(value, bool)
    return real and not (isinstance(value, float) and math.isnan(value)) and lo <= value <= hi


def _number(path: Path, field: str, value: object, lo: float, hi: float, unit: str = "") -> float:
    """`value` as a float if it is a real number (not a bool) in [lo, hi], else a CheckpointError naming `field`."""
    if not _real_in(value, lo, hi):
        unit = f" {unit}" if unit else ""
        raise CheckpointError(f"{path}: {field} must be a number in [{lo:g}, {hi:g}]{unit}, got {short_repr(value)}")
    return float(value)


def _model_config(path: Path, value: object) -> DTXNetConfig:
    """The model's shape: its type and sizes, each checked before a tensor is made of them."""
    _keys(path, "model_config", value, {f.name for f in dataclasses.fields(DTXNetConfig)}, required={"type"})
    for key, v in value.items():
        if key != "type":
            lo, hi = MODEL_SIZES[key]
            if type(v) is not int or not lo <= v <= hi:
                got = short_repr(v)
                raise CheckpointError(f"{path}: model_config.{key} must be an integer in {lo}..{hi}, got {got}")
    try:
        return DTXNetConfig(**value)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: model_config.type: {exc}") from exc


def _keys(path: Path, field: str, value: object, known: set[str], required: set[str] | None = None) -> None:
    """A CheckpointError naming `field` unless it is a mapping of known keys holding the required ones."""
    if not isinstance(value, dict):
        keys = ", ".join(sorted(known))
        raise CheckpointError(f"{path}: {field} must be a mapping of {keys}, got {short_repr(value)}")
    unknown = sorted(map(str, set(value) - known))
    if unknown:
        raise CheckpointError(f"{path}: {field}.{unknown[0]}: unknown key; {field} has {', '.join(sorted(known))}")
    missing = sorted((known if required is None else required) - set(value))
    if missing:
        raise CheckpointError(f"{path}: {field} lacks {', '.join(missing)}")


def _model(path: Path, config: DTXNetConfig, state_dict: object) -> DTXNet:
    _check_finite(path, state_dict)
    try:
        model = DTXNet(config)
        model.load_state_dict(state_dict)
    except Exception as exc:  # torch's own errors: missing, unexpected or misshapen tensors
        raise CheckpointError(f"{path}: the weights do not fit the model it names: {one_line(exc)}") from exc
    return model.eval()


def _normalisation(path: Path, value: object, dims: int) -> Normalisation:
    """Mean and std of the joint state: `dims` finite numbers each, std > 0."""
    _keys(path, "normalisation", value, {"mean", "std"})
    for key, items in value.items():
        if not isinstance(items, list | tuple) or len(items) != dims:
            raise CheckpointError(f"{path}: normalisation.{key} must be {dims} numbers, got {short_repr(items)}")
        lo = 1e-6 if key == "std" else -NORM_BOUND  # Normalisation.fit floors the std at 1e-6
        for i, v in enumerate(items):
            _number(path, f"normalisation.{key}[{i}]", v, lo, NORM_BOUND)
    return Normalisation.from_dict(value)


def _calibration(path: Path, value: object) -> SoundCalibration:
    _keys(path, "calibration", value, {"v_thre", "v_ref"})
    for key, v in value.items():
        lo, hi, unit = RANGES[f"sound.{key}"]
        _number(path, f"calibration.{key}", v, lo, hi, unit)
    try:
        return SoundCalibration(**value)
    except ValueError as exc:
        raise CheckpointError(f"{path}: calibration: {exc}") from exc


SECTIONS = {"image": ImageConfig, "train": TrainConfig}  # the config sections a checkpoint stores
# Keys added after checkpoints first stored their section, with the value every older one was trained with.
ADDED = {"train": {"history": 1}}


def _settings(path: Path, data: dict, field: str, section: str) -> object:
    """The image or train settings it was trained with, checked as the config file's [image] or [train]."""
    if field not in data:  # only image_config may be absent: saved before dtxd stored it
        return checked(str(path), section, SECTIONS[section], {})
    value = data[field]
    table = {k: list(v) if isinstance(v, tuple) else v for k, v in value.items()} if isinstance(value, dict) else value
    if isinstance(table, dict):
        table = ADDED.get(section, {}) | table
    try:
        settings = checked(str(path), section, SECTIONS[section], table, label=field)
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from exc
    # A key left out would silently take today's default, not what the model was trained with.
    missing = sorted({f.name for f in dataclasses.fields(settings)} - set(table))
    if missing:
        raise CheckpointError(f"{path}: {field} lacks {', '.join(missing)}")
    return settings


def _control_rate(path: Path, value: object) -> float | None:
    """Hz of the runs trained on; None: saved before dtxd stored it. 1000 Hz or 0.1 Hz cannot run."""
    if value is None:
        return None
    lo, hi, _ = RANGES["collect.rate"]
    if not _real_in(value, lo, hi):
        raise CheckpointError(
            f"{path}: control_rate must be a positive number of Hz, got {short_repr(value)};"
            f" dtxd runs at {lo:g}-{hi:g} Hz"
        )
    return float(value)


def _datasets(path: Path, value: object) -> list[dict]:
    """The runs trained on (for the reports): a list of mappings with their steps."""
    ok = isinstance(value, list) and all(
        isinstance(d, dict) and type(d.get("steps")) is int and d["steps"] >= 0 for d in value
    )
    if not ok:
        raise CheckpointError(f"{path}: datasets must be a list of runs with their steps, got {short_repr(value)}")
    return value


class Checkpoint:
    """A loaded checkpoint: the model in eval mode, its normalisation and calibrations.

    Every field is checked when it is opened, so that a damaged or hand-edited file is refused
    with one line naming the file and the field, not later with a traceback.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        data = _read(self.path)
        self.data = data
        # The metadata first: its checks cost microseconds, building the model a tenth of a second.
        config = _model_config(self.path, data["model_config"])
        self.normalisation = _normalisation(self.path, data["normalisation"], config.joint_dim)
        self.calibration = _calibration(self.path, data["calibration"])
        self.image_config = _settings(self.path, data, "image_config", "image")
        self.train_config = _settings(self.path, data, "train_config", "train")
        if self.train_config.history != config.history:
            raise CheckpointError(
                f"{self.path}: train_config.history = {self.train_config.history} differs from "
                f"model_config.history = {config.history}: the weights fit the model's"
            )
        self.control_rate = _control_rate(self.path, data.get("control_rate"))
        data["datasets"] = _datasets(self.path, data.get("datasets", []))
        self.model = _model(self.path, config, data["state_dict"])

    @property
    def type(self) -> str:
        return self.model.config.type
