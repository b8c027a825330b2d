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

import ctypes
import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.config import ControlConfig
from dtxd.dtxnet.model import IMAGE_SIZE, DTXNet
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


def _blas_one_thread() -> Callable[[], object]:
    """A call that makes NumPy's OpenBLAS run this thread's products on this thread alone (or a no-op).

    OpenBLAS splits a product above about 2.6e5 multiply-adds over its threads, and the
    rollout's (5 x 128) @ (128 x 512) is over that line: on a busy 2-core machine the split
    waits for a core and costs more than it saves. openblas_set_num_threads_local (OpenBLAS
    0.3.27+) sets the count for the calling thread only, so the rest of the process keeps its own.
    """
    libs = Path(np.__file__).parent.parent / "numpy.libs"
    for lib in sorted(libs.glob("libscipy_openblas*.so*")) + sorted(libs.glob("libopenblas*.so*")):
        try:
            fn = ctypes.CDLL(str(lib)).openblas_set_num_threads_local
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
        return functools.partial(fn, 1)
    return lambda: None


_ONE_BLAS_THREAD = _blas_one_thread()


def _check(what: str, x: np.ndarray) -> None:
    """_require_finite at the cost of one reduction when every value is finite (NaN and inf survive a sum)."""
    if not np.isfinite(x.sum()):
        _require_finite(what, x)


class _NumpyDTXNet:
    """The float32 arithmetic of one DTXNET at control time, in NumPy: h(0), the rollout of o, BPTT.

    The same function as DTXNet.init_state and rollout (torch.lstm) with torch.autograd on them,
    to float32 rounding: a control period is a few hundred tiny operations, each costing torch
    several microseconds of dispatch and autograd bookkeeping, NumPy about one. Three identities
    save most of the arithmetic: u_embed and f_update's input weights are one linear map of u
    (2 -> 4H, not 2 -> H -> 4H); every candidate starts from the same h(0), so its first recurrent
    product is one row; sigmoid(x) = (1 + tanh(x / 2)) / 2 with the halving folded into the
    weights (exact in binary), so one tanh serves all four gates.
    """

    def __init__(self, model: DTXNet) -> None:
        def w(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().double().numpy()

        self.config = c = model.config
        self.H = H = c.hidden
        self.init_w, self.init_b = w(model.f_init.weight).astype(np.float32), w(model.f_init.bias).astype(np.float32)
        cell = model.f_update
        half = np.ones(4 * H)
        half[: 2 * H] = half[3 * H :] = 0.5  # i, f, o: sigmoid(x) = (1 + tanh(x / 2)) / 2; g: tanh(x)
        ih, embed = w(cell.weight_ih), w(model.u_embed.weight)
        self.u_gates = ((ih @ embed).T * half).astype(np.float32)  # (motors, 4H)
        self.u_gates_b = ((ih @ w(model.u_embed.bias) + w(cell.bias_ih) + w(cell.bias_hh)) * half).astype(np.float32)
        self.hh_t = (w(cell.weight_hh).T * half).astype(np.float32)  # (H, 4H)
        self.hh = w(cell.weight_hh).astype(np.float32)  # (4H, H): BPTT works with the true pre-activations
        self.u_back = (ih @ embed).astype(np.float32)  # (4H, motors)
        self.task_w0 = w(model.f_task.weight)[0].astype(np.float32)
        self.task_b0 = np.float32(w(model.f_task.bias)[0])
        self.convs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        if model.encoder is not None:
            mods = list(model.encoder)
            for conv, bn in zip(mods[0::3], mods[1::3], strict=False):
                scale = w(bn.weight) / np.sqrt(w(bn.running_var) + bn.eps)
                shift = w(bn.bias) - w(bn.running_mean) * scale
                weight = (w(conv.weight).reshape(conv.out_channels, -1) * scale[:, None]).astype(np.float32)
                bias = (w(conv.bias) * scale + shift)[:, None].astype(np.float32)
                self.convs.append((weight, bias, np.zeros((conv.in_channels, 0, 0), np.float32)))

    def features(self, image: np.ndarray) -> np.ndarray:
        """The encoder (5 x conv 3x3 stride 2, BatchNorm in eval folded in, ReLU) as im2col matmuls: (256,)."""
        x = image
        for k, (weight, bias, pad) in enumerate(self.convs):
            ch, h, wd = x.shape
            if pad.shape != (ch, h + 1, wd + 1):
                pad = np.zeros((ch, h + 1, wd + 1), np.float32)
                self.convs[k] = (weight, bias, pad)
            pad[:, 1:, 1:] = x  # row and column 0: the zero padding; the stride never reaches past the last
            s0, s1, s2 = pad.strides
            cols = np.lib.stride_tricks.as_strided(
                pad, (ch, 3, 3, h // 2, wd // 2), (s0, s1, s2, 2 * s1, 2 * s2), writeable=False
            ).reshape(ch * 9, -1)
            y = weight @ cols
            y += bias
            np.maximum(y, 0.0, out=y)
            x = y.reshape(-1, h // 2, wd // 2)
        return x.reshape(-1)

    def init_state(self, parts: list[np.ndarray]) -> np.ndarray:
        x = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return np.tanh(self.init_w @ x + self.init_b)

    def rollout(self, h0: np.ndarray, u: np.ndarray, keep: bool) -> tuple[np.ndarray, list | None]:
        """o(1..T) (B, T) from h(0) (H,) over u (B, T, motors); `keep`: the activations BPTT needs."""
        H = self.H
        b, steps, _ = u.shape
        gates_x = np.ascontiguousarray(u.transpose(1, 0, 2)) @ self.u_gates  # (T, B, 4H), halved for i, f, o
        gates_x += self.u_gates_b
        c = np.zeros((b, H), np.float32)
        hs = np.empty((steps, b, H), np.float32)
        tape = [] if keep else None
        g = gates_x[0]
        g += h0 @ self.hh_t  # one row: every candidate starts from h(0)
        for t in range(steps):
            if t:
                g = hs[t - 1] @ self.hh_t
                g += gates_x[t]
            z = np.tanh(g)
            a = z * 0.5
            a += 0.5  # sigmoid of the i, f, o pre-activations (their halving is in the weights)
            i, f, gg, o = a[:, :H], a[:, H : 2 * H], z[:, 2 * H : 3 * H], a[:, 3 * H :]
            c_prev = c
            c = f * c_prev
            c += i * gg
            tc = np.tanh(c)
            np.multiply(o, tc, out=hs[t])
            if tape is not None:
                tape.append((a, z, c_prev, tc))
        return (hs @ self.task_w0).T + self.task_b0, tape

    def gradient(self, tape: list, row: int, d_o: np.ndarray) -> np.ndarray:
        """dL/du (T, motors) of candidate `row` by BPTT, given dL/do(1..T) (T,)."""
        H = self.H
        steps = len(tape)
        d_gates = np.empty((steps, 4 * H), np.float32)
        dh_next = np.zeros(H, np.float32)
        dc_next = np.zeros(H, np.float32)
        for t in range(steps - 1, -1, -1):
            a, z, c_prev, tc = tape[t]
            a, z, c_prev, tc = a[row], z[row], c_prev[row], tc[row]
            i, f, gg, o = a[:H], a[H : 2 * H], z[2 * H : 3 * H], a[3 * H :]
            dh = dh_next + d_o[t] * self.task_w0
            dc = dc_next + dh * o * (1.0 - tc * tc)
            dg = d_gates[t]  # dL/d(pre-activation), sigmoid' = s (1 - s), tanh' = 1 - tanh^2
            dg[:H] = dc * gg * i * (1.0 - i)
            dg[H : 2 * H] = dc * c_prev * f * (1.0 - f)
            dg[2 * H : 3 * H] = dc * i * (1.0 - gg * gg)
            dg[3 * H :] = dh * tc * o * (1.0 - o)
            dc_next = dc * f
            dh_next = dg @ self.hh
        return d_gates @ self.u_back


def _loss_np(target: np.ndarray, o: np.ndarray, alpha: float, quiet: float, k: int) -> tuple[np.ndarray, tuple]:
    """L_control per candidate (task_loss with dim=1, in float32) and what its gradient needs."""
    steps = o.shape[-1]
    asked = target > 0
    if k == 0:
        weight = np.where(asked, np.float32(alpha), np.float32(quiet))
        err = target - o
        return (weight * err * err).mean(axis=1), (weight, err)
    best, near, chain = None, asked, []
    for d in range(-k, k + 1):
        index = np.clip(np.arange(steps) + d, 0, steps - 1)
        e = (target - o[..., index]) ** 2
        chain.append((index, e, best))
        best = e if best is None else (best + e - abs(best - e)) / 2
        near = near | asked[..., index]
    wa = np.where(asked, np.float32(alpha), np.float32(0.0))
    wq = np.where(near, np.float32(0.0), np.float32(quiet))
    return (wa * best + wq * o * o).mean(axis=1), (wa, wq, chain)


def _loss_grad_np(target: np.ndarray, o: np.ndarray, saved: tuple, k: int, row: int) -> np.ndarray:
    """dL/do (T,) of candidate `row`'s loss (o: the (B, T) predictions; saved: _loss_np's)."""
    steps = o.shape[-1]
    if k == 0:
        weight, err = saved
        return np.float32(-2.0 / steps) * weight * err[row]
    wa, wq, chain = saved
    o = o[row]
    d_o = np.float32(2.0 / steps) * wq * o
    d_best = wa / np.float32(steps)
    for index, e, prev in reversed(chain):  # best = min(prev, e) spelt (prev + e - |prev - e|) / 2
        if prev is None:
            d_e = d_best
        else:
            s = np.sign(prev[row] - e[row])
            d_e, d_best = d_best * (1 + s) / 2, d_best * (1 - s) / 2
        np.add.at(d_o, index, d_e * np.float32(-2.0) * (target - o[index]))
    return d_o.astype(np.float32)


class DTXNetController:
    """Optimises the command sequence of one DTXNET, period after period."""

    def __init__(
        self,
        checkpoint: Checkpoint,
        config: ControlConfig | None = None,
        quiet: float = 1.0,
        tolerance: int = 0,
        engine: str = "torch",
    ) -> None:
        """`quiet` weighs L_control where no target is asked, `tolerance` the ticks a strike may be off
        (1 and 0: the paper's loss; PlannerConfig). `engine`: "torch" (the model's modules and
        torch.autograd, the daemon's) or "numpy" (the same float32 sums in NumPy with BPTT by hand,
        2-4 times faster; tests/test_planner_fast.py). Not yet the default: its rounding differs,
        and over a lockstep minute the default's Random score on seeds 0-4 moved 0.735 -> 0.771."""
        if engine not in ("numpy", "torch"):
            raise ValueError(f"planner engine must be numpy or torch, got {engine!r}")
        self.engine = engine
        self.checkpoint = checkpoint
        self.quiet, self.tolerance = quiet, tolerance
        self.model = checkpoint.model
        self.config = config or ControlConfig()
        c = self.config
        motors = self.model.config.command_dim
        levels = torch.linspace(c.u_min, c.u_max, c.N1 - 1)
        self._constants = levels[:, None, None].expand(c.N1 - 1, c.T_control, motors)
        self._gammas = torch.linspace(0.0, c.gamma_max, c.N2)[:, None, None]
        self._np = _NumpyDTXNet(self.model) if engine == "numpy" else None
        self._np_constants = self._constants.numpy().astype(np.float32)
        self._np_gammas = self._gammas.numpy().astype(np.float32)
        norm = checkpoint.normalisation
        self._mean, self._std = np.asarray(norm.mean), np.asarray(norm.std)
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
        self._np_previous = np.zeros((self.config.T_control, self.model.config.command_dim), np.float32)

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
        if self._np is not None:
            _ONE_BLAS_THREAD()
            with np.errstate(all="ignore"):  # an overflow is caught below, by name, as NonFiniteError
                return self._step_numpy(joints, image, target, history)
        return self._step_torch(joints, image, target, history)

    def _step_numpy(
        self, joints: np.ndarray | None, image: np.ndarray | None, target: np.ndarray, history: np.ndarray | None
    ) -> ControlStep:
        """Steps a-f as _step_torch, in NumPy float32 (_NumpyDTXNet)."""
        c, m, net = self.config, self.model.config, self._np
        goal = np.asarray(target, dtype=np.float32)
        if goal.shape != (c.T_control,):
            raise ValueError(f"target must have T_control = {c.T_control} values, got shape {goal.shape}")
        _check("target", goal)
        parts = []  # (a)
        if m.history > 1:
            rows = np.array(history, dtype=np.float32)
            if rows.shape != (m.history, m.tick_dim):
                raise ValueError(f"history must be {m.history} rows of {m.tick_dim} values, got shape {rows.shape}")
            _check("history input", rows)
            rows[:, : m.joint_dim] = (rows[:, : m.joint_dim] - self._mean) / self._std
            parts.append((rows if m.uses_joints else rows[:, m.joint_dim :]).reshape(-1))
        elif m.uses_joints:
            j = np.asarray(joints)
            _check("joints input", j)
            parts.append(((j - self._mean) / self._std).astype(np.float32))
        if m.uses_image:
            im = np.asarray(image, dtype=np.float32)
            _check("image input", im)
            parts.append(net.features(im))
        h0 = net.init_state(parts)
        _check("initial state h(0) of DTXNET", h0)
        previous = self._np_previous  # (b)
        candidates = np.concatenate([previous[1:], previous[-1:]])[None]
        candidates = np.concatenate([candidates, self._np_constants])
        o, tape = net.rollout(h0, candidates, keep=True)  # (c)
        _check("prediction o of DTXNET (candidates)", o)
        losses, saved = _loss_np(goal, o, c.alpha, self.quiet, self.tolerance)  # (d)
        _check("loss L_control (candidates)", losses)
        best = int(np.argmin(losses))
        d_o = _loss_grad_np(goal, o, saved, self.tolerance, best)
        g = net.gradient(tape, best, d_o)  # (e) BPTT
        _check("gradient dL_control/du", g)
        norm = np.float32(np.sqrt(np.dot(g.reshape(-1), g.reshape(-1))))
        u_best = candidates[best]
        direction = g / norm if np.isfinite(norm) and norm > 0 else np.zeros_like(g)
        refined = np.clip(u_best[None] - self._np_gammas * direction[None], c.u_min, c.u_max).astype(np.float32)
        r_o = np.empty((len(refined), c.T_control), np.float32)
        r_o[0] = o[best]  # gamma = 0: refined[0] is u_best, already rolled out
        if len(refined) > 1:
            r_o[1:] = net.rollout(h0, refined[1:], keep=False)[0]
        _check("prediction o of DTXNET (refined)", r_o)
        r_losses, _ = _loss_np(goal, r_o, c.alpha, self.quiet, self.tolerance)
        _check("loss L_control (refined)", r_losses)
        k = int(np.argmin(r_losses))
        _check("command u_opt", refined[k])
        self._np_previous = refined[k]
        return ControlStep(
            u_send=refined[k, 1].copy(),  # (f)
            u_seq=refined[k].copy(),
            o_pred=r_o[k].copy(),
            loss=float(r_losses[k]),
            gamma=float(self._np_gammas[k, 0, 0]),
            candidates=candidates,
            refined=refined,
        )

    def _step_torch(
        self, joints: np.ndarray | None, image: np.ndarray | None, target: np.ndarray, history: np.ndarray | None
    ) -> ControlStep:
        """Steps a-f on the model's torch modules, with torch.autograd for BPTT (the reference)."""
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
