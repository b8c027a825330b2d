"""The training report: loss curves, lowest validation L_o per type, and an unrolled prediction."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, also where a display exists
import matplotlib.pyplot as plt
import numpy as np
import torch

from dtxd.dtxnet.data import Windows
from dtxd.dtxnet.model import DTXNet
from dtxd.dtxnet.train import predict

PAPER_ORDER = "1- > 2- > 3-, 1+ > 2+ > 3+, 1- > 1+, 2- > 2+, 3- > 3+ (3+ best)"
RELATIONS = (("1-", "2-"), ("2-", "3-"), ("1+", "2+"), ("2+", "3+"), ("1-", "1+"), ("2-", "2+"), ("3-", "3+"))


def loss_curves(histories: dict[str, list[dict]], path: Path) -> None:
    """L_o, L_j, L_i and L per epoch for every type: training solid, validation dashed."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, key in zip(axes.flat, ("L_o", "L_j", "L_i", "L"), strict=True):
        for k, (kind, history) in enumerate(histories.items()):
            epochs = [r["epoch"] for r in history]
            colour = f"C{k}"
            ax.plot(epochs, [r["train"][key] for r in history], color=colour, label=f"{kind} train")
            ax.plot(epochs, [r["val"][key] for r in history], color=colour, ls="--", label=f"{kind} val")
        ax.set_title(key)
        if any(r["train"][key] > 0 for h in histories.values() for r in h):
            ax.set_yscale("log")  # a type without this loss part has only zeros
        ax.set_xlabel("epoch")
    axes.flat[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def best_bars(best: dict[str, float], path: Path) -> None:
    """The lowest validation L_o of every type (the paper's Fig. of training results)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    kinds = list(best)
    ax.bar(kinds, [best[k] for k in kinds], color=["C0" if k.endswith("-") else "C1" for k in kinds])
    ax.set_ylabel("lowest validation L_o")
    ax.set_title("DTXNET types")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def relations(best: dict[str, float]) -> list[tuple[str, bool]]:
    """Each of the paper's orderings 'a > b' (b has the lower L_o) and whether it held here."""
    return [(f"{a} > {b}", best[a] > best[b]) for a, b in RELATIONS if a in best and b in best]


def inference_figure(model: DTXNet, windows: Windows, path: Path, steps: int = 10) -> None:
    """DTXNET unrolled `steps` from a validation window with a hit, against what happened."""
    o = windows.o[:, 0].numpy()
    starts = [t for t in windows.val if t + steps < len(o) and o[t + 1 : t + steps + 1].max() > 0]
    start = int(starts[len(starts) // 2] if starts else windows.val[0])
    idx = np.array([start])
    horizon = windows.horizon
    windows.horizon = steps
    try:
        b = windows.batch(idx)
    finally:
        windows.horizon = horizon
    model.eval()
    with torch.no_grad():
        pred = predict(model, b)
    norm = windows.normalisation
    actual_j = norm.invert(b["target_joints"][0].numpy())
    pred_j = norm.invert(pred.joints[0].numpy()) if pred.joints is not None else None
    t = np.arange(1, steps + 1)
    rows = 3 if pred.image is not None else 2
    fig = plt.figure(figsize=(12, 2.6 * rows))
    grid = fig.add_gridspec(rows, 4)
    ax = fig.add_subplot(grid[0, :])
    ax.plot(t, b["target_o"][0, :, 0], "k.-", label="measured o")
    ax.plot(t, pred.o[0, :, 0], "r.-", label="predicted o")
    ax.set_ylabel("task state o")
    ax.set_title(f"type {model.config.type}: unrolled {steps} steps from step {start}")
    ax.legend()
    for k, (name, cols) in enumerate((("angle (rad)", (0, 1)), ("velocity (rad/s)", (2, 3)), ("torque (N m)", (4, 5)))):
        ax = fig.add_subplot(grid[1, k])
        for c, style in zip(cols, ("C0", "C1"), strict=True):
            ax.plot(t, actual_j[:, c], color=style, label="measured")
            if pred_j is not None:
                ax.plot(t, pred_j[:, c], color=style, ls="--", label="predicted")
        ax.set_title(name, fontsize=9)
    ax = fig.add_subplot(grid[1, 3])
    ax.plot(t, b["u"][0].numpy())
    ax.set_title("command u (N m)", fontsize=9)
    if pred.image is not None:
        ax = fig.add_subplot(grid[2, :])
        strip_actual = np.hstack([b["target_mask"][0, i, 0].numpy() for i in range(steps)])
        strip_pred = np.hstack([pred.image[0, i, 0].numpy() for i in range(steps)])
        ax.imshow(np.vstack([strip_actual, strip_pred]), cmap="gray", vmin=0, vmax=1)
        ax.set_axis_off()
        ax.set_title("images: measured (top), predicted (bottom)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def markdown(best: dict[str, float], epochs: dict[str, int], meta: dict) -> str:
    """The report's table and the paper's orderings."""
    lines = [
        "# DTXNET training report",
        "",
        f"Dataset: {meta.get('datasets')}. Seed {meta.get('seed')}. {meta.get('epochs')} epochs.",
        "",
        "| type | lowest validation L_o | epoch |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {best[k]:.4f} | {epochs[k]} |" for k in best]
    lines += ["", f"The paper's ordering (higher L_o > lower): {PAPER_ORDER}.", ""]
    lines += [f"- {rel}: {'holds' if ok else 'does not hold'}" for rel, ok in relations(best)]
    return "\n".join(lines) + "\n"
