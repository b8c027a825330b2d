"""One real-time eval run in a process of its own, for tests that run several side by side.

`python -m tests.support.realtime_eval CONFIG MODELS CONTROLLER TARGETS SECONDS SEED` prints the
run's record (without its series) as one JSON line. A process, not a thread: a lockstep run in
the test's own process would hold the GIL the real-time run waits for.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from dtxd.config import load
from dtxd.experiments.evaluate import run_one

ROOT = Path(__file__).resolve().parents[2]


def start(config: Path, models: Path, controller: str, targets: str, seconds: float, seed: int) -> subprocess.Popen:
    """The run, started; `result` reads it."""
    argv = [sys.executable, "-m", "tests.support.realtime_eval", str(config), str(models), controller, targets]
    return subprocess.Popen([*argv, str(seconds), str(seed)], cwd=ROOT, stdout=subprocess.PIPE, text=True)


def result(proc: subprocess.Popen, timeout: float = 180.0) -> dict:
    """The record of a run that `start` started, once it has ended."""
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"the real-time run failed ({proc.returncode}); its stderr is above"
    return json.loads(out.splitlines()[-1])


def main(argv: list[str]) -> None:
    config, models, controller, targets, seconds, seed = argv
    r = run_one(load(Path(config)), controller, targets, float(seconds), int(seed), Path(models), None, False)
    print(json.dumps({k: v for k, v in r.items() if k not in ("series", "_frames")}, default=float))


if __name__ == "__main__":
    main(sys.argv[1:])
