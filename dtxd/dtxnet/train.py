"""Training of DTXNET (paper Sec. II-C, II-E-5): L_train = w_j L_j + w_i L_i + w_o L_o, Adam."""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from dtxd.dtxnet.config import TrainConfig
from dtxd.dtxnet.data import Windows
from dtxd.dtxnet.model import DTXNet, DTXNetConfig, Prediction
from dtxd.perception.task import task_loss

log = logging.getLogger(__name__)


@dataclass
class Losses:
    """One evaluation of L_train and its parts (0 where a type has no such part)."""

    L: float = 0.0
    L_o: float = 0.0
    L_j: float = 0.0
    L_i: float = 0.0


def compute_losses(pred: Prediction, b: dict[str, torch.Tensor], cfg: TrainConfig) -> tuple[torch.Tensor, Losses]:
    L_o = task_loss(b["target_o"], pred.o, cfg.alpha)
    L = cfg.w_o * L_o
    parts = Losses(L_o=L_o.item())
    if pred.joints is not None:
        L_j = nn.functional.mse_loss(pred.joints, b["target_joints"])
        L = L + cfg.w_j * L_j
        parts.L_j = L_j.item()
    if pred.image is not None:
        L_i = nn.functional.mse_loss(pred.image, b["target_mask"])
        L = L + cfg.w_i * L_i
        parts.L_i = L_i.item()
    parts.L = L.item()
    return L, parts


def predict(model: DTXNet, b: dict[str, torch.Tensor]) -> Prediction:
    """The model's forward on a batch of windows, with their history rows where it has one."""
    return model(b["joints"], b["image"], b["u"], b.get("history"))


@dataclass
class EpochRecord:
    """Mean losses of one epoch on the training and the validation windows."""

    epoch: int
    train: Losses
    val: Losses
    seconds: float


@dataclass
class TrainResult:
    """The kept model (lowest validation L_o) and the whole history."""

    model: DTXNet
    best_epoch: int
    best_val_L_o: float
    history: list[EpochRecord] = field(default_factory=list)
    windows_per_second: float = 0.0

    def history_dicts(self) -> list[dict]:
        return [asdict(r) for r in self.history]


def evaluate(model: DTXNet, windows: Windows, starts: np.ndarray, cfg: TrainConfig) -> Losses:
    """Mean losses over the given windows, in eval mode (BatchNorm uses its running stats)."""
    model.eval()
    total, n = Losses(), 0
    with torch.no_grad():
        for i in range(0, len(starts), 256):
            chunk = starts[i : i + 256]
            b = windows.batch(chunk)
            _, parts = compute_losses(predict(model, b), b, cfg)
            for k in ("L", "L_o", "L_j", "L_i"):
                setattr(total, k, getattr(total, k) + getattr(parts, k) * len(chunk))
            n += len(chunk)
    return Losses(**{k: v / n for k, v in asdict(total).items()})


def train(
    model_config: DTXNetConfig,
    windows: Windows,
    cfg: TrainConfig,
    progress: Callable[[EpochRecord, TrainResult], None] | None = None,
) -> TrainResult:
    """Train one DTXNET for cfg.epochs; keep the epoch with the lowest validation L_o."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise ValueError(f"--device {cfg.device}: no CUDA device is available here")
    if model_config.history != windows.history:
        raise ValueError(f"a model of history {model_config.history} needs windows of it, got {windows.history}")
    windows = windows.to(cfg.device)
    model = DTXNet(model_config).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    result = TrainResult(model=model, best_epoch=-1, best_val_L_o=math.inf)
    best_state = None
    seen, busy = 0, 0.0
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.perf_counter()
        model.train()
        order = rng.permutation(windows.train)
        total, n = Losses(), 0
        for i in range(0, len(order), cfg.batch_size):
            chunk = order[i : i + cfg.batch_size]
            if len(chunk) < 2:  # BatchNorm needs two samples
                continue
            b = windows.batch(chunk)
            loss, parts = compute_losses(predict(model, b), b, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            for k in ("L", "L_o", "L_j", "L_i"):
                setattr(total, k, getattr(total, k) + getattr(parts, k) * len(chunk))
            n += len(chunk)
        busy += time.perf_counter() - t0
        seen += n
        train_losses = Losses(**{k: v / max(n, 1) for k, v in asdict(total).items()})
        val_losses = evaluate(model, windows, windows.val, cfg)
        record = EpochRecord(epoch, train_losses, val_losses, time.perf_counter() - t0)
        result.history.append(record)
        if val_losses.L_o < result.best_val_L_o:
            result.best_val_L_o, result.best_epoch = val_losses.L_o, epoch
            best_state = copy.deepcopy(model.state_dict())
        if progress is not None:
            progress(record, result)
    if best_state is None:  # every epoch's validation loss was NaN: there is no model to keep
        raise ValueError(
            f"training diverged: the validation L_o was not finite in any of {cfg.epochs} epochs "
            f"(last {result.history[-1].val.L_o}); lower [train] lr or check the datasets"
        )
    model.load_state_dict(best_state)
    model.to("cpu").eval()
    result.windows_per_second = seen / busy if busy else 0.0
    return result
