"""What one control period gives (ControlStep), and the error a non-finite value raises: no torch here.

The control task and the baselines use them without loading a model, so that babbling and
the oracle start without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ControlStep:
    """The result of one period."""

    u_send: np.ndarray  # (motors,) N m: u_opt(i=1)
    u_seq: np.ndarray  # (T, motors): the whole optimised sequence
    o_pred: np.ndarray  # (T,): predicted o(1..T) of u_seq
    loss: float  # L_control of u_seq
    gamma: float  # the step size that won (0: the gradient step did not help)
    candidates: np.ndarray  # (N1, T, motors): step b's minibatch
    refined: np.ndarray  # (N2, T, motors): step e's minibatch, one per gamma


class NonFiniteError(RuntimeError):
    """A period met a NaN or an infinity; the message names where (input, prediction, loss, command)."""
