"""The data-scaling curve: control quality against the minutes of babbling a model was trained on.

`python -m dtxd.experiments.scaling EVAL_DIR... --out FILE.png` reads the `results.json` of
several `dtxd eval` runs (one per model) and plots, per controller and target generation, the
mean and spread over seeds of F1 and of the score against the training data's length.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

METRICS = ("f1", "score")


def _label(row: dict) -> str:
    """The model's type and the planner preset, e.g. `1-, ready planner`."""
    kind = row["model"].removeprefix("dtxnet-").removesuffix(".pt")
    return f"{kind}, {row['planner']['preset']} planner"


def points(folders: list[Path], rate: float = 15.0) -> dict[tuple[str, str], list[tuple[float, dict]]]:
    """(model and planner, targets) -> [(minutes of data, {metric: (mean, std)})], sorted by minutes."""
    runs = [r for f in folders for r in json.loads((f / "results.json").read_text())["results"]]
    grouped: dict[tuple[str, str], dict[float, list[dict]]] = {}
    for r in runs:
        if r.get("trained_on_steps"):
            minutes = r["trained_on_steps"] / rate / 60.0
            grouped.setdefault((_label(r), r["targets"]), {}).setdefault(minutes, []).append(r)
    return {
        key: [
            (m, {k: (float(np.mean([r[k] for r in rs])), float(np.std([r[k] for r in rs]))) for k in METRICS})
            for m, rs in sorted(by_minutes.items())
        ]
        for key, by_minutes in grouped.items()
    }


def plot(curves: dict, out: Path) -> None:
    """One panel per metric and target generation, one line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = sorted({t for _, t in curves})
    fig, axes = plt.subplots(len(METRICS), len(targets), figsize=(5 * len(targets), 6), squeeze=False)
    for (label, target), pts in sorted(curves.items()):
        minutes = [m for m, _ in pts]
        for row, metric in enumerate(METRICS):
            ax = axes[row][targets.index(target)]
            mean = np.array([v[metric][0] for _, v in pts])
            std = np.array([v[metric][1] for _, v in pts])
            ax.errorbar(minutes, mean, yerr=std, marker="o", capsize=3, label=label)
            ax.set(xlabel="minutes of babbling trained on", ylabel=metric, title=f"{target} targets")
            ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dtxd.experiments.scaling", description=__doc__)
    p.add_argument("evals", type=Path, nargs="+", help="dtxd eval output folders, one per model")
    p.add_argument("--out", type=Path, default=Path("data-scaling.png"))
    args = p.parse_args(argv)
    curves = points(args.evals)
    plot(curves, args.out)
    print(json.dumps({f"{c}/{t}": pts for (c, t), pts in curves.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
