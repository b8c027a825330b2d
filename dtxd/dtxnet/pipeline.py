"""`dtxd train`: train one or all six types on recorded runs, save checkpoints and the report."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from dtxd import progress
from dtxd.dataset import DatasetError, Run, open_run
from dtxd.dtxnet import checkpoint, report
from dtxd.dtxnet.data import split_windows
from dtxd.dtxnet.model import DTXNetConfig
from dtxd.dtxnet.train import EpochRecord, TrainConfig, TrainResult, train
from dtxd.perception.image import ImageConfig
from dtxd.perception.task import SoundCalibration
from dtxd.settings import RANGES
from dtxd.versions import versions


def _progress(bar, kind: str, epochs: int):
    """An epoch callback that moves `bar` on, with the epoch's losses as its postfix.

    Off a terminal the bar draws nothing, so each epoch is a line of its own: a training into a
    log file or the journal shows that it is alive and how it goes.
    """

    def show(rec: EpochRecord, result: TrainResult) -> None:
        t, v = rec.train, rec.val
        best = f"best {result.best_val_L_o:.4f} @ {result.best_epoch}"
        losses = f"train L {t.L:.4f} (L_o {t.L_o:.4f})  val L_o {v.L_o:.4f}  {best}"
        bar.set_postfix_str(losses, refresh=False)
        if bar.disable:
            bar.write(f"train {kind} epoch {rec.epoch}/{epochs} ({rec.seconds:.0f} s): {losses}", file=sys.stderr)
        bar.update()

    return show


def _check_rate(run: Run) -> None:
    """A DatasetError naming the run unless its control_rate is a number of Hz the daemon can run at.

    The checkpoint stores it and the daemon runs at it: 1000 Hz or 0.1 Hz would be refused only
    when the checkpoint is opened, after the training.
    """
    rate = run.attrs.get("control_rate")
    lo, hi, _ = RANGES["collect.rate"]
    if rate is None:
        return  # reported below with the others: the runs must share one rate
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not lo <= rate <= hi:
        raise DatasetError(f"{run.path}: control_rate is {rate!r}, not a rate in {lo:g}-{hi:g} Hz")


def train_types(
    datasets: list[Path],
    types: list[str],
    out: Path,
    cfg: TrainConfig,
    calibration: SoundCalibration,
    image_config: ImageConfig,
) -> dict[str, dict]:
    """Train each type, write out/dtxnet-<type>.pt and the report; returns a summary per type."""
    runs = [open_run(p) for p in datasets]
    for run in runs:
        _check_rate(run)
    rates = {r.attrs.get("control_rate") for r in runs}
    if len(rates) != 1 or None in rates:
        raise ValueError(f"the runs must share one recorded control_rate, got {sorted(map(str, rates))}")
    rate = rates.pop()
    windows = split_windows(runs, cfg.T_train, calibration, cfg.train_fraction, cfg.history)
    print(
        f"{len(runs)} run(s), {len(windows.train)} training and {len(windows.val)} validation windows of "
        f"{cfg.T_train} steps; {int((windows.o > 0).sum())} steps with sound",
        file=sys.stderr,
    )
    meta = [{"path": str(r.path), "id": r.dataset_id, "steps": r.n_steps} for r in runs]
    out.mkdir(parents=True, exist_ok=True)
    summary, histories = {}, {}
    for kind in types:
        with progress.bars(), progress.bar(cfg.epochs, f"train {kind}", "epoch") as bar:
            model = DTXNetConfig(type=kind, history=cfg.history)
            result = train(model, windows, cfg, _progress(bar, kind, cfg.epochs))
        path = out / f"dtxnet-{kind}.pt"
        digest = checkpoint.save(
            path, result, cfg, windows.normalisation, calibration, image_config, meta, control_rate=rate
        )
        summary[kind] = {
            "checkpoint": path.name,
            "sha256": digest,
            "best_val_L_o": result.best_val_L_o,
            "best_epoch": result.best_epoch,
            "windows_per_second": result.windows_per_second,
            "train_seconds": sum(r.seconds for r in result.history),
        }
        histories[kind] = result.history_dicts()
        if kind.endswith("+") or len(types) == 1:
            report.inference_figure(result.model, windows, out / f"inference-{kind}.png")
        print(f"[{kind}] kept epoch {result.best_epoch}: val L_o {result.best_val_L_o:.4f} -> {path}", file=sys.stderr)
    _write_report(out, summary, histories, cfg, meta)
    return summary


def _write_report(out: Path, summary: dict, histories: dict, cfg: TrainConfig, meta: list[dict]) -> None:
    best = {k: v["best_val_L_o"] for k, v in summary.items()}
    report.loss_curves(histories, out / "losses.png")
    report.best_bars(best, out / "best_val_L_o.png")
    info = {"datasets": [m["path"] for m in meta], "seed": cfg.seed, "epochs": cfg.epochs}
    (out / "report.md").write_text(report.markdown(best, {k: v["best_epoch"] for k, v in summary.items()}, info))
    record = {
        "types": summary,
        "relations": dict(report.relations(best)),
        "train_config": cfg.__dict__,
        "datasets": meta,
        "versions": versions(),
        "torch_threads": torch.get_num_threads(),
    }
    (out / "report.json").write_text(json.dumps(record, indent=2) + "\n")
