"""How well the shipped default and the paper's 1- rank command sequences against the twin's truth (issue 22)."""

from __future__ import annotations

import os

from dtxd import assets
from dtxd.config import Config
from dtxd.experiments.ranking import rank

SEEDS, QUICK_SEEDS = (0, 1, 2), (0,)
STATES, QUICK_STATES = 40, 3  # branched states per seed
# The outside probe of issue 22 (its states: ticks 1-6 before the default's missed targets;
# its candidates: the oracle's own 32), for the default, beside what this benchmark measures.
PROBE = {"objective_rank_corr": 0.18, "objective_auc": 0.46, "o_auc": 0.75}


def checkpoints() -> dict[str, str]:
    """The checkpoints compared: the daemon's default and the paper's 1-, both shipped."""
    return {"default": str(assets.path(assets.DEFAULT_MODEL)), "paper 1-": str(assets.models() / "dtxnet-1-.pt")}


def run(quick: bool = False) -> dict:
    """Both checkpoints on the same branched states of the default's Random runs: `--quick` takes 3 states of 1 seed."""
    cfg = Config()  # the shipped default under the default planner, as `dtxd run` runs it
    seeds, states = (QUICK_SEEDS, QUICK_STATES) if quick else (SEEDS, STATES)
    jobs = os.cpu_count() or 1
    paths = checkpoints()
    doc = rank(cfg, list(paths.values()), seeds, states, jobs)
    by_path, missed = doc.pop("checkpoints"), doc.pop("missed")
    doc.pop("per_state")
    config = doc.pop("config")
    return {
        "command": f"dtxd rank {' '.join(paths.values())} --seeds {len(seeds)} --states {states} --jobs {jobs}",
        **doc,
        "config": {k: config[k] for k in ("control", "planner", "sound")},
        "checkpoints": {name: {"path": path, **by_path[path]} for name, path in paths.items()},
        "missed": {
            "states": missed["states"],
            "checkpoints": {name: missed["checkpoints"][path] for name, path in paths.items() if missed["states"]},
        },
        "probe_default": PROBE,
        "targets": {"default_objective_auc_min": 0.7, "default_objective_rank_corr_min": 0.5},
    }
