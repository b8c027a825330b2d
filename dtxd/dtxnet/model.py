"""The DTXNET network of the paper (Sec. II-A, II-E-3), in its six types.

    h(0)   = f_init(s_init(t))          (eq. init)
    h(i+1) = f_update([h(i); u(i)])     (eq. update)  LSTM, cell c(0) = 0
    s(i+1) = f_robot(h(i+1))            (eq. state)   "+" types, training only
    o(i+1) = f_task(h(i+1))             (eq. out)

Type "1" uses the Joint State, "2" the image, "3" both; "+" also predicts the robot state.

Beyond the paper, `history` = K > 1 gives f_init the last K ticks instead of s(t) alone (eq. 1,
eq:init, with a longer s_init(t), which Sec. II-A allows to differ from s(i+1)):
h(0) = f_init([x(t-K+1); ...; x(t)]), x(tau) = [s(tau); o(tau); u(tau-1)], with s the Joint
State (types 1 and 3), o the measured task state and u(tau-1) the command applied over the
period that ended at tau. The image stays the current frame's. K = 1 is the paper's network.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import torch
from torch import nn

TYPES = ("1-", "2-", "3-", "1+", "2+", "3+")
CHANNELS = (3, 4, 8, 16, 32, 64)  # image in (mask, flow x, flow y) -> 64 x 2 x 2 = 256
IMAGE_SIZE = 64


@dataclass(frozen=True)
class DTXNetConfig:
    """Shape of one DTXNET: its type and sizes (the paper's values by default)."""

    type: str = "3+"
    joint_dim: int = 6  # angle, velocity and torque of 2 motors
    command_dim: int = 2  # torque of 2 motors
    hidden: int = 128
    task_dim: int = 1
    history: int = 1  # ticks f_init sees; 1: the paper's s(t) alone

    def __post_init__(self) -> None:
        if self.type not in TYPES:
            raise ValueError(f"DTXNET type must be one of {', '.join(TYPES)}, got {self.type!r}")
        if self.history < 1:
            raise ValueError(f"DTXNET history must be >= 1 tick, got {self.history}")

    @property
    def uses_joints(self) -> bool:
        return self.type[0] in "13"

    @property
    def uses_image(self) -> bool:
        return self.type[0] in "23"

    @property
    def predicts_state(self) -> bool:
        return self.type[1] == "+"

    @property
    def tick_dim(self) -> int:
        """Width of one history row as the data gives it: [s; o; u(tau-1)], s whether used or not."""
        return self.joint_dim + self.task_dim + self.command_dim

    @property
    def init_dim(self) -> int:
        """Inputs of f_init: the Joint State or the K history rows, and the 256 image features."""
        if self.history > 1:
            joints = self.history * (self.tick_dim - (0 if self.uses_joints else self.joint_dim))
        else:
            joints = self.joint_dim if self.uses_joints else 0
        return joints + (4 * CHANNELS[-1] if self.uses_image else 0)

    def as_dict(self) -> dict:
        return asdict(self)


def _encoder() -> nn.Sequential:
    """3x64x64 -> 256: five 3x3 stride-2 convolutions, each with BatchNorm and ReLU."""
    layers: list[nn.Module] = []
    for cin, cout in itertools.pairwise(CHANNELS):
        layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.BatchNorm2d(cout), nn.ReLU()]
    return nn.Sequential(*layers, nn.Flatten())


def _decoder(hidden: int) -> nn.Sequential:
    """h -> 1x64x64: the encoder mirrored, the last layer with Sigmoid and no BatchNorm."""
    chans = (CHANNELS[-1], *reversed(CHANNELS[1:-1]), 1)  # 64, 32, 16, 8, 4, 1
    layers: list[nn.Module] = [nn.Linear(hidden, CHANNELS[-1] * 4), nn.Unflatten(1, (CHANNELS[-1], 2, 2))]
    for k, (cin, cout) in enumerate(itertools.pairwise(chans)):
        layers.append(nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1))
        layers += [nn.Sigmoid()] if k == len(chans) - 2 else [nn.BatchNorm2d(cout), nn.ReLU()]
    return nn.Sequential(*layers)


@dataclass
class Prediction:
    """Outputs of one unrolled DTXNET: o(1..T), and s(1..T) for the "+" types."""

    o: torch.Tensor  # (B, T, task_dim)
    joints: torch.Tensor | None = None  # (B, T, joint_dim), normalised
    image: torch.Tensor | None = None  # (B, T, 1, 64, 64)


class DTXNet(nn.Module):
    """One DTXNET of a given type."""

    def __init__(self, config: DTXNetConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = _encoder() if c.uses_image else None
        self.f_init = nn.Linear(c.init_dim, c.hidden)
        self.u_embed = nn.Linear(c.command_dim, c.hidden)
        self.f_update = nn.LSTMCell(c.hidden, c.hidden)
        self.f_task = nn.Linear(c.hidden, c.task_dim)
        self.f_robot_joints = nn.Linear(c.hidden, c.joint_dim) if c.predicts_state and c.uses_joints else None
        self.f_robot_image = _decoder(c.hidden) if c.predicts_state and c.uses_image else None

    def init_state(
        self, joints: torch.Tensor | None, image: torch.Tensor | None, history: torch.Tensor | None = None
    ) -> torch.Tensor:
        """h(0) = f_init(s_init(t)) (eq. 1, eq:init); tanh keeps it in the LSTM's hidden range.

        With history K > 1, `history` (B, K, tick_dim) replaces `joints` (its last row holds s(t)).
        """
        c, parts = self.config, []
        if c.history > 1:
            parts.append(self._history_input(history))
        elif c.uses_joints:
            parts.append(joints)
        if c.uses_image:
            parts.append(self.encoder(image))
        return torch.tanh(self.f_init(torch.cat(parts, dim=1)))

    def _history_input(self, history: torch.Tensor | None) -> torch.Tensor:
        """The K rows [s; o; u(tau-1)] flattened, without s for the image-only types."""
        c = self.config
        if history is None or history.shape[1:] != (c.history, c.tick_dim):
            got = None if history is None else tuple(history.shape)
            raise ValueError(f"DTXNET with history {c.history} needs rows (B, {c.history}, {c.tick_dim}), got {got}")
        return (history if c.uses_joints else history[..., c.joint_dim :]).flatten(1)

    def rollout(self, h0: torch.Tensor, u: torch.Tensor, with_state: bool = False) -> Prediction:
        """Unroll over u(0..T-1) (B, T, command_dim) from h(0); f_robot only if `with_state`."""
        hidden = self._unroll(h0, self.u_embed(u))  # (B, T, hidden)
        pred = Prediction(o=self.f_task(hidden))  # (eq. out)
        if with_state and self.f_robot_joints is not None:
            pred.joints = self.f_robot_joints(hidden)  # (eq. state)
        if with_state and self.f_robot_image is not None:
            b, t, _ = hidden.shape
            image = self.f_robot_image(hidden.reshape(b * t, -1))
            pred.image = image.reshape(b, t, 1, IMAGE_SIZE, IMAGE_SIZE)
        return pred

    def _unroll(self, h0: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """h(1..T) = f_update applied T times from (h(0), c(0) = 0) (eq. update), in one fused call.

        torch.lstm is the kernel of nn.LSTM, run on f_update's LSTMCell weights: the same sums as
        a Python loop over the cell, in one operation, which halves a control period's compute.
        """
        cell = self.f_update
        weights = [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh]
        state = (h0[None], torch.zeros_like(h0)[None])
        hidden, *_ = torch.lstm(x, state, weights, True, 1, 0.0, self.training, False, True)
        return hidden

    def forward(
        self,
        joints: torch.Tensor | None,
        image: torch.Tensor | None,
        u: torch.Tensor,
        history: torch.Tensor | None = None,
    ) -> Prediction:
        """The training-time forward: h(0) from s_init, then o and (for "+" types) s over T steps."""
        return self.rollout(self.init_state(joints, image, history), u, with_state=True)
