"""What a model was trained with: its image pipeline, its sound calibration and its control rate.

The checkpoint is the source of truth, not the config: perception or a rate other than
training's feed the model inputs it never saw. A config key left at its default yields to the
checkpoint; a key set to another value is refused, naming it, unless the caller overrides the
checkpoint with the config.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.settings import ConfigError

if TYPE_CHECKING:  # torch: only a DTXNET policy needs it, and its caller has loaded the checkpoint
    from dtxd.dtxnet.checkpoint import Checkpoint

log = logging.getLogger("dtxd")

OVERRIDE = "--override-checkpoint"


@dataclass(frozen=True)
class Trained:
    """The perception settings and the rate a controller runs with."""

    image: ImageConfig
    calibration: SoundCalibration | None  # None: neither the config nor a checkpoint has one
    rate: float  # Hz, the control rate

    def as_dict(self) -> dict:
        cal = self.calibration.as_dict() if self.calibration else None
        return {"image": dataclasses.asdict(self.image), "calibration": cal, "control_rate": self.rate}


def trained_settings(cfg, checkpoint: Checkpoint | None, override: bool = False) -> Trained:
    """The checkpoint's settings, or the config's without a checkpoint (the baselines).

    A ConfigError names every config key set to a value other than the checkpoint's, unless
    `override`: then the config's value is used, with a warning.
    """
    if checkpoint is None:
        return Trained(cfg.image, cfg.sound.calibration(), cfg.collect.rate)
    rate = checkpoint.control_rate
    if rate is None:
        log.warning(
            "%s does not store its control rate (saved before dtxd stored it): using [collect] rate = %g",
            checkpoint.path,
            cfg.collect.rate,
        )
        rate = cfg.collect.rate
    stored = {
        "image": dataclasses.asdict(checkpoint.image_config),
        "sound": checkpoint.calibration.as_dict(),
        "collect": {"rate": rate},
    }
    used, clashes = {}, []
    for section, values in stored.items():
        mine, default = getattr(cfg, section), type(getattr(cfg, section))()
        used[section] = dict(values)
        for key, theirs in values.items():
            value = getattr(mine, key)
            # A config cannot tell a key written at its default from one left out: both yield.
            if value == getattr(default, key) or value == theirs:
                continue
            clash = f"[{section}] {key} = {_toml(value)} differs from the checkpoint's {_toml(theirs)}"
            if not override:
                clashes.append(clash)
                continue
            log.warning("%s (%s): using the config's, as %s asks", clash, checkpoint.path, OVERRIDE)
            used[section][key] = value
    if clashes:
        them = "it" if len(clashes) == 1 else "them"
        raise ConfigError(f"{'; '.join(clashes)} ({checkpoint.path}); remove {them} or pass {OVERRIDE}")
    return Trained(ImageConfig(**used["image"]), SoundCalibration(**used["sound"]), used["collect"]["rate"])


def _toml(value: object) -> str:
    """A value as the config file writes it."""
    if isinstance(value, tuple):
        return "[" + ", ".join(map(_toml, value)) + "]"
    return repr(value)
