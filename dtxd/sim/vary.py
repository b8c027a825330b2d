"""Seeded variation of the twin within ranges plausible for the real rig (`dtxd eval --vary`, `collect --vary`).

The nominal twin (`WorldParams()`) is one arm, one drum and one room. A real rig differs from it
and from day to day: its servos' gear losses and current sensors, the links' stiffness, where
the drum stands, the room's noise. `varied(seed)` draws each parameter of KNOBS from its range,
the same for the same seed; why each range is plausible is in hardware.md ("Varied twins").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from dtxd.sim.params import WorldParams

# The draws have a generator of their own: the seed's drum noise stays what it is on the nominal twin.
VARY_STREAM = 2
AXES = "xyz"


@dataclass(frozen=True)
class Knob:
    """One varied parameter: the WorldParams field it sets and the range it is drawn from."""

    section: str  # a WorldParams field: servo, link1, link2, drum or sound
    field: str  # the field of that section
    low: float
    high: float
    index: int | None = None  # the component of a tuple field (the drum's x, y, z)
    log: bool = False  # log-uniform: a scale, drawn as likely halved as doubled

    @property
    def name(self) -> str:
        """Its key in a run's record: section.field, with the axis of a component."""
        axis = "" if self.index is None else f".{AXES[self.index]}"
        return f"{self.section}.{self.field}{axis}"

    def draw(self, rng: np.random.Generator) -> float:
        """One value from the range, to the six digits the MJCF model carries (so the record is the physics)."""
        if self.log:
            value = np.exp(rng.uniform(np.log(self.low), np.log(self.high)))
        else:
            value = rng.uniform(self.low, self.high)
        return float(f"{value:.6g}")

    def get(self, params: WorldParams) -> float:
        """Its value in `params`."""
        value = getattr(getattr(params, self.section), self.field)
        return float(value if self.index is None else value[self.index])

    def set(self, params: WorldParams, value: float) -> WorldParams:
        """`params` with this parameter at `value`."""
        section = getattr(params, self.section)
        if self.index is not None:
            old = list(getattr(section, self.field))
            old[self.index] = value
            value = tuple(old)
        return dataclasses.replace(params, **{self.section: dataclasses.replace(section, **{self.field: value})})


# Both servos share one draw of the gear losses and of the sensor noise (one batch of servos);
# each link has its own stiffness. The ranges around the nominal values: hardware.md "Varied twins".
KNOBS: tuple[Knob, ...] = (
    Knob("servo", "damping", 0.006, 0.018),  # N m s/rad
    Knob("servo", "frictionloss", 0.015, 0.035),  # N m
    Knob("servo", "current_noise", 0.0035, 0.0105),  # N m
    Knob("link1", "youngs_modulus", 0.72e9, 1.08e9),  # Pa
    Knob("link2", "youngs_modulus", 0.72e9, 1.08e9),  # Pa
    Knob("drum", "head_centre", 0.365, 0.395, index=0),  # m
    Knob("drum", "head_centre", 0.045, 0.075, index=1),  # m
    Knob("drum", "head_centre", -0.15, -0.13, index=2),  # m
    Knob("sound", "room_noise", 0.001, 0.004, log=True),  # full scale
)


def varied(seed: int, base: WorldParams | None = None) -> WorldParams:
    """The twin of `seed`: `base` (default the nominal twin) with every knob drawn from its range."""
    rng = np.random.default_rng([seed, VARY_STREAM])
    params = base or WorldParams()
    for knob in KNOBS:
        params = knob.set(params, knob.draw(rng))
    return params


def twin(seed: int, vary: bool) -> WorldParams:
    """The world parameters of a run: `varied(seed)` with `vary`, else the nominal twin."""
    return varied(seed) if vary else WorldParams()


def drawn(params: WorldParams) -> dict[str, float]:
    """The knobs' values in `params`, for a run's record."""
    return {knob.name: knob.get(params) for knob in KNOBS}
