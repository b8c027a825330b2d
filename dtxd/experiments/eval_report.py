"""The report of `dtxd eval`: the table (mean and spread over seeds) and the plots."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dtxd.perception.task import onsets

RATE = 15.0  # Hz, the control rate of the series
TARGETS = ("constant", "random")
STRIP_FOR = (("3+", "constant"), ("default", "constant"), ("oracle", "constant"))  # time plots; frames where filmed


def _cell(row: dict, key: str, digits: int) -> str:
    mean, std = row[key], row[f"{key}_std"]
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if len(row["seeds"]) > 1 else f"{mean:.{digits}f}"


def table(rows: list[dict]) -> str:
    """A markdown table, one row per controller and target generation; mean ± std over the seeds."""
    cols = ("controller", "targets", "seeds", "score", "precision", "recall", "F1", "volume error", "unrequested/min")
    cols += ("p50 ms", "p99 ms", "overruns")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [r["controller"], r["targets"], str(len(r["seeds"])), _cell(r, "score", 4), _cell(r, "precision", 2)]
        cells += [_cell(r, "recall", 2), _cell(r, "f1", 2), _cell(r, "volume_error", 2)]
        cells += [_cell(r, "unrequested_per_min", 1), f"{r['latency_ms_p50']:.1f}", f"{r['latency_ms_p99']:.1f}"]
        lines.append("| " + " | ".join([*cells, str(r["overruns"])]) + " |")
    return "\n".join(lines) + "\n"


def plots(rows: list[dict], results: list[dict], out: Path) -> None:
    """scores.png (mean and spread over seeds), and per-run time plots and frame strips of the first seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    names = list(dict.fromkeys(r["controller"] for r in rows))
    gens = list(dict.fromkeys(r["targets"] for r in rows))  # constant, random, then any scores
    width = 0.8 / max(1, len(gens))
    for k, gen in enumerate(gens):
        found = [next((r for r in rows if r["controller"] == n and r["targets"] == gen), None) for n in names]
        vals = [r["score"] if r else np.nan for r in found]
        spread = [r["score_std"] if r else 0.0 for r in found]
        where = np.arange(len(names)) + (k - (len(gens) - 1) / 2) * width
        bars = ax.bar(where, vals, width, yerr=spread, capsize=2, label=gen.rsplit("/", 1)[-1])
        ax.bar_label(bars, fmt="%.3f", fontsize=7)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylabel("average L_o^control, mean and std over seeds (lower is better)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "scores.png", dpi=100)
    plt.close(fig)
    first_seed = results[0]["seed"] if results else 0
    for r in results:
        if (r["controller"], r["targets"]) not in STRIP_FOR or r["seed"] != first_seed:
            continue
        series = r["series"]
        t = np.arange(len(series["target"])) / RATE
        fig, ax = plt.subplots(figsize=(11, 3.5))
        ax.plot(t, series["target"], "k", drawstyle="steps-mid", label="target")
        ax.plot(t, series["predicted"], "r", alpha=0.7, label="predicted (1 step ahead)")
        ax.plot(t, series["measured"], "C0", label="measured")
        ax.set_xlim(0, min(20.0, t[-1] if len(t) else 1))
        ax.set_xlabel("time (s)")
        ax.set_ylabel("task state o")
        name = "the oracle" if r["controller"] == "oracle" else f"type {r['controller']}"
        ax.set_title(f"{name}, {r['targets']} targets, seed {r['seed']} ({r['clock']})")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"control-{r['controller']}-{r['targets']}.png", dpi=100)
        plt.close(fig)
        frames, hits = r["_frames"], onsets(series["measured"])
        if len(frames) >= 10:
            centre = int(hits[0]) if len(hits) else len(frames) // 2
            start = min(max(0, centre - 5), len(frames) - 10)
            strip = np.hstack(frames[start : start + 10])
            cv2.imwrite(
                str(out / f"frames-{r['controller']}-{r['targets']}.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR)
            )
