"""Branched counterfactual windows (twin only): what several sequences truly do from the states a controller visits.

Issue 22's upper bound on the data routes. The ranking benchmark's branches (ranking.py) hold,
at each state the visiting controller reaches 1-6 ticks before a target, the joint state s(t),
the command being applied u(0), and for each candidate sequence u(0..T-1) its true o(1..T) in
a copy of the twin. Each candidate becomes one training window: the same s_init with different
u and o, the contrast between sequences from one state that neither babbling nor a
controller's own runs show. Only a twin can be branched; a real robot cannot record this.

  python -m dtxd.experiments.counterfactual collect --config C --seed 1000 --seeds 8 --states 60 --out F.npz
  python -m dtxd.experiments.counterfactual train --like CHECKPOINT --windows F.npz --out F.pt DATASET...

`collect` branches the runs of `[daemon] model` under the config's planner (the seeds must
stay clear of the eval's); `train` trains the type of CHECKPOINT with its train config on the
datasets as `dtxd train` does, the counterfactual windows added to the training side only, so
its validation L_o is that of the datasets alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from dtxd.config import load
from dtxd.dataset import open_run
from dtxd.dtxnet import checkpoint
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.data import Windows, split_windows
from dtxd.dtxnet.train import train
from dtxd.experiments.ranking import Branch, branch_all
from dtxd.versions import versions


def windows_of(branches: Sequence[Branch], visiting: str) -> dict[str, np.ndarray]:
    """One window per candidate and state: s(t) (W, 6), u(0..T-1) (W, T, motors), o(t) (W,), true o(1..T) (W, T)."""
    joints, u, o_now, o = [], [], [], []
    for b in branches:
        plan = b.scored[visiting]
        sequences = np.concatenate([b.sequences, plan.plan[None]])
        sequences[-1, 0] = b.applied  # the world applies u(0) whatever the plan says
        joints.append(np.repeat(b.joints[None], len(sequences), axis=0))
        u.append(sequences)
        o_now.append(np.full(len(sequences), b.o_now))
        o.append(np.concatenate([b.true_o, plan.plan_true_o[None]]))
    return {
        "joints": np.concatenate(joints),
        "u": np.concatenate(u),
        "o_now": np.concatenate(o_now),
        "o": np.concatenate(o),
    }


def collect(config: Path, seeds: Sequence[int], states: int, jobs: int, out: Path) -> int:
    """Branch the visiting runs of `seeds` and write their windows to `out` (.npz, with what made them)."""
    cfg = load(config)
    visiting = str(cfg.daemon.model)
    branches = branch_all(cfg, [visiting], seeds, states, jobs)
    arrays = windows_of(branches, visiting)
    meta = {
        "visiting": {"model": visiting, "sha256": file_hash(visiting), "planner": dataclasses.asdict(cfg.planner)},
        "config": str(config),
        "seeds": list(seeds),
        "states": len(branches),
        "windows": len(arrays["u"]),
        "versions": versions(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, meta=json.dumps(meta), **arrays)
    print(f"{len(branches)} states, {len(arrays['u'])} windows -> {out}", file=sys.stderr)
    return 0


def with_counterfactuals(w: Windows, cf: dict[str, np.ndarray]) -> Windows:
    """`w` with the counterfactual windows appended as rows of their own, and their starts on the training side.

    Each window takes T + 1 rows: s(t), o(t) and u(0) at its start, then o(1..T) and u(1..T-1).
    The later rows' joints are unknown (the branch keeps only o), so only types that predict o
    alone from s(t) may train on them, and the images are left out (1-).
    """
    n, T, motors = cf["u"].shape
    if w.horizon != T:
        raise ValueError(f"the windows hold {T} steps, training unrolls {w.horizon}")
    s = torch.as_tensor(w.normalisation.apply(cf["joints"]), dtype=torch.float32)
    u = np.concatenate([cf["u"], np.zeros((n, 1, motors))], axis=1).reshape(-1, motors)
    o = np.concatenate([cf["o_now"][:, None], cf["o"]], axis=1).reshape(-1, 1)
    rows = len(w.u) + n * (T + 1)
    return dataclasses.replace(
        w,
        joints=torch.cat([w.joints, s[:, None].expand(n, T + 1, s.shape[1]).reshape(-1, s.shape[1])]),
        image=torch.zeros(rows, 3, 1, 1),
        mask=torch.zeros(rows, 1, 1, 1),
        u=torch.cat([w.u, torch.as_tensor(u, dtype=torch.float32)]),
        o=torch.cat([w.o, torch.as_tensor(o, dtype=torch.float32)]),
        train=np.concatenate([w.train, len(w.u) + (T + 1) * np.arange(n)]),
    )


def train_with(like: Path, windows: Path, datasets: Sequence[Path], out: Path, seed: int | None) -> int:
    """Train CHECKPOINT's type with its train config on `datasets` plus the counterfactual `windows`."""
    base = Checkpoint(like)
    model = base.model.config
    if model.uses_image or model.type.endswith("+") or model.history > 1:
        raise ValueError(
            f"{like}: a {model.type} (history {model.history}); counterfactual windows hold o alone: 1- only"
        )
    cfg = base.train_config if seed is None else dataclasses.replace(base.train_config, seed=seed)
    runs = [open_run(p) for p in datasets]
    w = split_windows(runs, cfg.T_train, base.calibration, cfg.train_fraction)
    with np.load(windows) as f:
        cf = {k: f[k] for k in ("joints", "u", "o_now", "o")}
        meta = json.loads(str(f["meta"]))
    print(f"{len(w.train)} dataset and {len(cf['u'])} counterfactual training windows", file=sys.stderr)
    result = train(model, with_counterfactuals(w, cf), cfg)
    datasets_meta = [{"path": str(r.path), "id": r.dataset_id, "steps": r.n_steps} for r in runs]
    rows = int(cf["u"].shape[0] * (cf["u"].shape[1] + 1))
    datasets_meta.append({"path": str(windows), "id": file_hash(windows)[:12], "steps": rows, "counterfactual": meta})
    checkpoint.save(
        out,
        result,
        cfg,
        w.normalisation,
        base.calibration,
        base.image_config,
        datasets_meta,
        control_rate=base.control_rate,
    )
    print(f"kept epoch {result.best_epoch}: val L_o {result.best_val_L_o:.4f} -> {out}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dtxd.experiments.counterfactual", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="branch a controller's runs into counterfactual windows")
    c.add_argument("--config", type=Path, required=True)
    c.add_argument("--seed", type=int, default=1000, help="first seed of the visiting runs (keep clear of the eval's)")
    c.add_argument("--seeds", type=int, default=8)
    c.add_argument("--states", type=int, default=60, help="branched states per seed")
    c.add_argument("--jobs", type=int, default=2)
    c.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("train", help="train a 1- on datasets plus counterfactual windows")
    t.add_argument("datasets", type=Path, nargs="+")
    t.add_argument("--like", type=Path, required=True, help="the checkpoint whose type and train config to use")
    t.add_argument("--windows", type=Path, required=True)
    t.add_argument("--seed", type=int, help="the training seed (default: the checkpoint's)")
    t.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.command == "collect":
        seeds = range(args.seed, args.seed + args.seeds)
        return collect(args.config, seeds, args.states, args.jobs, args.out)
    return train_with(args.like, args.windows, args.datasets, args.out, args.seed)


if __name__ == "__main__":
    sys.exit(main())
