"""Real-time control by DTXNET (paper Sec. II-D): one period of the optimisation, steps a-f.

a. h(0) = f_init(s_init(t)) (eq. 1); with a history of K > 1 ticks (beyond the paper),
   s_init(t) is the K rows [s; o; u(tau-1)] of tau = t-K+1..t (dtxd.dtxnet.model).
b. Candidates: the previous optimised sequence shifted by one step (its last command
   repeated), and N1 - 1 constant sequences splitting [u_min, u_max] evenly.
c. Roll each out T_control steps, predicting o only (f_robot is skipped).
d. L_control = L_o between the target sequence and the predicted o(1..T_control).
e. For the best candidate, g = dL_control/du by backpropagation through time (eq. opt):
   u - gamma g / |g| for N2 values of gamma splitting [0, gamma_max]; roll out, keep the best.
f. Send u_opt(i=1): u_opt(i=0) is already being applied while this period computes.

A non-finite input, prediction, loss, gradient or command is never passed on: `step` raises
NonFiniteError naming it (the caller stops controlling), so NaN never reaches the servos.
"""

from __future__ import annotations

import numpy as np
import torch

from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.config import ControlConfig
from dtxd.dtxnet.model import IMAGE_SIZE
from dtxd.dtxnet.step import ControlStep, NonFiniteError
from dtxd.perception.task import task_loss


def _require_finite(what: str, x: np.ndarray | torch.Tensor) -> None:
    """Raise NonFiniteError naming `what` unless every value of x is finite."""
    values = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=float)
    bad = ~np.isfinite(values)
    if bad.any():
        raise NonFiniteError(
            f"non-finite {what}: {int(bad.sum())} of {values.size} values (e.g. {values[bad].flat[0]}); "
            "no command was computed"
        )


class DTXNetController:
    """Optimises the command sequence of one DTXNET, period after period."""

    def __init__(
        self, checkpoint: Checkpoint, config: ControlConfig | None = None, quiet: float = 1.0, tolerance: int = 0
    ) -> None:
        """`quiet` weighs L_control where no target is asked, `tolerance` the ticks a strike may be off
        (1 and 0: the paper's loss; PlannerConfig)."""
        self.checkpoint = checkpoint
        self.quiet, self.tolerance = quiet, tolerance
        self.model = checkpoint.model
        self.config = config or ControlConfig()
        c = self.config
        motors = self.model.config.command_dim
        levels = torch.linspace(c.u_min, c.u_max, c.N1 - 1)
        self._constants = levels[:, None, None].expand(c.N1 - 1, c.T_control, motors)
        self._gammas = torch.linspace(0.0, c.gamma_max, c.N2)[:, None, None]
        self._warm_up()

    def _warm_up(self) -> None:
        """Plan once on a zero state and forget it: torch's first call is slow enough to overrun the first tick."""
        m = self.model.config
        resting = self.checkpoint.normalisation.invert(np.zeros(m.joint_dim, np.float32))
        joints = resting if m.uses_joints else None
        image = np.zeros((3, IMAGE_SIZE, IMAGE_SIZE), np.float32) if m.uses_image else None
        history = None
        if m.history > 1:
            history = np.zeros((m.history, m.tick_dim), np.float32)
            history[:, : m.joint_dim] = resting
        self.reset()
        self.step(joints, image, np.zeros(self.config.T_control), history)
        self.reset()

    def reset(self) -> None:
        """Forget the previous sequence (start of a run)."""
        self._previous = torch.zeros(self.config.T_control, self.model.config.command_dim)

    def _h0(
        self, joints: np.ndarray | None, image: np.ndarray | None, history: np.ndarray | None = None
    ) -> torch.Tensor:
        m = self.model.config
        j = im = rows = None
        if m.history > 1:
            rows = self._history_rows(history)
        elif m.uses_joints:
            _require_finite("joints input", joints)
            j = torch.as_tensor(self.checkpoint.normalisation.apply(np.asarray(joints)), dtype=torch.float32)[None]
        if m.uses_image:
            _require_finite("image input", image)
            im = torch.as_tensor(image, dtype=torch.float32)[None]
        h0 = self.model.init_state(j, im, rows)
        _require_finite("initial state h(0) of DTXNET", h0)
        return h0

    def _history_rows(self, history: np.ndarray | None) -> torch.Tensor:
        """(1, K, tick_dim): the K measured rows [s; o; u(tau-1)], s normalised as in training."""
        m = self.model.config
        rows = np.array(history, dtype=np.float32)  # a copy: the caller's rows stay measured
        if rows.shape != (m.history, m.tick_dim):
            raise ValueError(f"history must be {m.history} rows of {m.tick_dim} values, got shape {rows.shape}")
        _require_finite("history input", rows)
        rows[:, : m.joint_dim] = self.checkpoint.normalisation.apply(rows[:, : m.joint_dim])
        return torch.as_tensor(rows)[None]

    def _losses(self, h0: torch.Tensor, u: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        o = self.model.rollout(h0.expand(len(u), -1), u).o[..., 0]  # (batch, T)
        return task_loss(target, o, self.config.alpha, dim=1, quiet=self.quiet, tolerance=self.tolerance), o

    def step(
        self,
        joints: np.ndarray | None,
        image: np.ndarray | None,
        target: np.ndarray,
        history: np.ndarray | None = None,
    ) -> ControlStep:
        """One period: the measured robot state (and history), the target o(1..T_control) -> the command to send."""
        c = self.config
        goal = torch.as_tensor(np.asarray(target, dtype=np.float32))
        if goal.shape != (c.T_control,):
            raise ValueError(f"target must have T_control = {c.T_control} values, got shape {tuple(goal.shape)}")
        _require_finite("target", goal)
        with torch.no_grad():
            h0 = self._h0(joints, image, history)  # (a)
        shifted = torch.cat([self._previous[1:], self._previous[-1:]])  # (b)
        candidates = torch.cat([shifted[None], self._constants]).requires_grad_(True)
        losses, o = self._losses(h0, candidates, goal)  # (c), (d)
        _require_finite("prediction o of DTXNET (candidates)", o)
        _require_finite("loss L_control (candidates)", losses)
        best = int(torch.argmin(losses))
        (g,) = torch.autograd.grad(losses[best], candidates)  # (e) BPTT
        g = g[best]
        _require_finite("gradient dL_control/du", g)
        norm = g.norm()
        u_best = candidates[best].detach()
        direction = g / norm if torch.isfinite(norm) and norm > 0 else torch.zeros_like(g)
        with torch.no_grad():
            refined = (u_best[None] - self._gammas * direction[None]).clamp(c.u_min, c.u_max)
            r_losses, r_o = self._losses(h0, refined, goal)
        _require_finite("prediction o of DTXNET (refined)", r_o)
        _require_finite("loss L_control (refined)", r_losses)
        k = int(torch.argmin(r_losses))
        _require_finite("command u_opt", refined[k])
        self._previous = refined[k]
        return ControlStep(
            u_send=refined[k, 1].numpy().copy(),  # (f)
            u_seq=refined[k].numpy().copy(),
            o_pred=r_o[k].numpy().copy(),
            loss=float(r_losses[k]),
            gamma=float(self._gammas[k]),
            candidates=candidates.detach().numpy().copy(),
            refined=refined.numpy().copy(),
        )
