"""The ranking benchmark (issue 22): does a checkpoint order command sequences as the true world does?

DTXNET's planner sends the sequence with the lowest L_control under its model, so it controls
well only if the model ranks sequences as the world does. In lockstep, the default controller
(`[daemon] model` under `[planner]`) runs under Random targets; at ticks 1-6 before a target
the world and the controllers are branched, and a set of candidate sequences is scored twice:
  true   a copy of the twin rolled out open loop with the sequence, through the safety layer as
         the control task would: o(1..T_control), and L_control on that o;
  model  a checkpoint's DTXNET from the same state: its predicted o(1..T_control), and L_control
         on it, exactly what its planner minimises.
The candidates: the checkpoint's planner's own plan, the oracle's plan, a grid of constant
torques, random switches, and the visiting planner's plan perturbed. Every sequence starts with
u(0) = the command already being applied, in both scorings, as the world applies it.

The scored checkpoints' planners run beside the visiting one for the whole run (their plans
are not sent), so each plans a branched state warm-started from its own previous plan, as in
control. Every checkpoint meets the same states and the same shared candidates, and a run is
deterministic per seed, so checkpoints scored in separate runs meet the same states too.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import multiprocessing
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from dtxd.config import Config
from dtxd.control.build import Policy, build_task, dtxnet_policy, safety_for, world_robot
from dtxd.control.controllers import dtxnet
from dtxd.control.robot import Observation, WorldRobot
from dtxd.control.safety import Safety, SafetyConfig
from dtxd.control.task import Controller, LockstepClock
from dtxd.control.timeline import make_pattern
from dtxd.control.trained import Trained, trained_settings
from dtxd.dtxnet.checkpoint import Checkpoint, file_hash
from dtxd.dtxnet.config import ControlConfig
from dtxd.dtxnet.step import ControlStep
from dtxd.experiments.oracle import Oracle, OracleConfig
from dtxd.perception.sound import band_peak
from dtxd.perception.task import SoundCalibration, onsets, task_loss
from dtxd.sim.world import World
from dtxd.versions import versions

LEADS = range(1, 7)  # ticks from a branched state to its target
GRID = 5  # constant torques per motor, evenly over [u_min, u_max]
SWITCHES = 12  # random sequences: a command a, then from a random step on a command b
PERTURBED = 12  # the visiting planner's plan plus Gaussian noise of SIGMA
SIGMA = 0.1  # N m
GOOD = 0.5  # a truly good sequence reaches this share of the asked o ...
NEAR = 1  # ... on the target tick or one beside it (the eval's tolerance for a hit)
WARM_UP = 30  # ticks (2 s) before the first branch: the run starts from rest, a state no later tick is in
TICKS_PER_STATE = 40  # the run gives up after this many ticks per wanted state (and 300 more)
SEED_STRIDE = 100_000  # keeps the random streams of (seed, tick) apart


@dataclass(frozen=True)
class Scored:
    """One checkpoint at one branched state: its planner's plan, and every candidate under its model."""

    plan: np.ndarray  # (T, motors) as its planner planned it, u(0) its own
    plan_loss: float  # L_control its planner reached
    plan_true_o: np.ndarray  # (T,) the plan in the true world, u(0) = the applied command
    model_o: np.ndarray  # (n + 1, T): the shared candidates, then the plan (u(0) = the applied command)
    model_objective: np.ndarray  # (n + 1,) L_control on model_o


@dataclass(frozen=True)
class Branch:
    """One branched state: its targets, the shared candidates with what they truly do, each checkpoint's view."""

    seed: int
    tick: int
    lead: int  # ticks from this state to its target, the first asked tick of the horizon
    joints: np.ndarray  # s(t): the joint state the planners start from
    target: np.ndarray  # o_target(1..T)
    applied: np.ndarray  # u(0), the command being applied
    o_now: float  # o the visiting run measured at this tick
    measured: np.ndarray  # (T,) and at the ticks of the horizon
    kinds: tuple[str, ...]  # per shared candidate: oracle, constant, switch, perturbed
    sequences: np.ndarray  # (n, T, motors), u(0) = applied
    true_o: np.ndarray  # (n, T)
    scored: dict[str, Scored]

    def candidates(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True o, model o and model objective of the candidates `name` scored: the shared ones, then its plan."""
        s = self.scored[name]
        return np.concatenate([self.true_o, s.plan_true_o[None]]), s.model_o, s.model_objective

    @property
    def missed(self) -> bool:
        """Whether the visiting run missed this state's target: no onset within NEAR ticks of it."""
        hits = onsets(self.measured, before=self.o_now)
        return not np.any(np.abs(hits - (self.lead - 1)) <= NEAR)


@dataclass
class _State:
    """What a branch keeps of the visiting run at one tick: the world, the heard audio, the inputs, the plans."""

    tick: int
    lead: int
    obs: Observation
    horizon: np.ndarray
    applied: np.ndarray
    world: World
    audio: np.ndarray
    plan: ControlStep  # the visiting controller's
    plans: dict[str, ControlStep]  # each scored checkpoint's


@dataclass
class _Visit:
    """What the scoring needs of the visiting run: its perception and rate, audio delay (samples), o at every tick."""

    trained: Trained
    delay: int
    measured: list[float] = dataclasses.field(default_factory=list)


def lead_for(seed: int, tau: int) -> int:
    """The lead at which the target of tick `tau` is branched: drawn once per target, so states spread over 1-6."""
    return int(np.random.default_rng([seed, tau]).integers(LEADS.start, LEADS.stop))


def first_lead(horizon: np.ndarray) -> int:
    """Ticks to the first asked hit of the horizon (1: the next tick); 0 without one."""
    asked = np.flatnonzero(np.asarray(horizon) > 0)
    return int(asked[0]) + 1 if len(asked) else 0


class _Brancher:
    """The visiting controller, unchanged, with the scored checkpoints' planners beside it; branches chosen ticks."""

    def __init__(self, inner: Controller, shadows: dict[str, Controller], robot: WorldRobot, rate: float) -> None:
        self.inner, self.shadows, self.robot, self.rate = inner, shadows, robot, rate
        self.name, self.needs_image = inner.name, inner.needs_image
        self.seed, self.wanted = 0, 0  # of the run, and the states it is to branch
        self.states: list[_State] = []
        self.full = threading.Event()  # set once the wanted states and the last one's horizon have been seen

    def reset(self) -> None:
        self.inner.reset()
        for shadow in self.shadows.values():
            shadow.reset()

    def step(self, obs: Observation, horizon: np.ndarray, applied: np.ndarray) -> ControlStep:
        plans = {name: shadow.step(obs, horizon, applied) for name, shadow in self.shadows.items()}
        plan = self.inner.step(obs, horizon, applied)
        k, lead = round(obs.t * self.rate), first_lead(horizon)
        if len(self.states) >= self.wanted:
            if k >= self.states[-1].tick + len(horizon):  # the last state's horizon is measured too
                self.full.set()
        elif k >= WARM_UP and lead in LEADS and lead == lead_for(self.seed, k + lead):
            self.states.append(self._keep(k, lead, obs, horizon, applied, plan, plans))
        return plan

    def _keep(self, k, lead, obs, horizon, applied, plan, plans) -> _State:
        world = World(self.robot.world.params)
        world.copy_from(self.robot.world)
        audio = self.robot.audio.copy()
        return _State(k, lead, obs, np.array(horizon, float), np.array(applied, float), world, audio, plan, plans)


class _Twin:
    """Open-loop rollouts from a branched state in copies of the true world, as the control task would run them."""

    def __init__(self, state: _State, safety: Safety, calibration: SoundCalibration, window: int) -> None:
        self.safety, self.calibration, self.window = safety, calibration, window
        self._after, self._sim = World(state.world.params), World(state.world.params)
        self._after.copy_from(state.world)
        self._angle = state.world.joint_state().angle  # what the brake of the first planned step compares with
        self._after.step(state.applied)  # u(0) is the same for every sequence: simulated once
        self._heard = self._hear(state.audio, self._after)

    @staticmethod
    def _hear(audio: np.ndarray, world: World) -> np.ndarray:
        """The heard window and the delay's samples after one more period of `world` (as `WorldRobot.read`)."""
        return np.concatenate([audio, world.pull_audio()])[-len(audio) :]

    def _o(self, audio: np.ndarray) -> float:
        v = band_peak(audio[: self.window], self._sim.params.sound.sample_rate)
        return float(self.calibration.task_state(v))

    def rollout(self, u: np.ndarray) -> np.ndarray:
        """o(1..T) of the sequence u (T, motors); its u(0) is the applied command whatever u says."""
        sim, heard, before = self._sim, self._heard, self._angle
        sim.copy_from(self._after)
        o = [self._o(heard)]
        for step in u[1:]:
            js = sim.joint_state()
            sim.step(self.safety.filter(step, js.angle, js.velocity, before))
            before = js.angle
            heard = self._hear(heard, sim)
            o.append(self._o(heard))
        return np.array(o)


class PlannerObjective:
    """A checkpoint's DTXNET as its planner judges sequences: h(0) = f_init(s_init), rollout of o, L_control."""

    def __init__(self, path: str, cfg: Config) -> None:
        self.checkpoint = Checkpoint(path)
        if getattr(self.checkpoint.model.config, "history", 1) > 1:  # beyond the paper: f_init over past ticks
            raise ValueError(f"{path}: f_init over a history of ticks is not scored yet; only s(t) alone (history 1)")
        self.trained = trained_settings(cfg, self.checkpoint)
        self.planner = dtxnet(self.checkpoint, cfg.control, cfg.planner, SafetyConfig.of(cfg))
        self.objective = objective(cfg)

    def score(self, obs: Observation, target: np.ndarray, sequences: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted o(1..T) and L_control of each sequence (n, T, motors) from the state of `obs`."""
        model, m = self.checkpoint.model, self.checkpoint.model.config
        joints = image = None
        if m.uses_joints:
            joints = torch.as_tensor(self.checkpoint.normalisation.apply(obs.joints), dtype=torch.float32)[None]
        if m.uses_image:
            image = torch.as_tensor(obs.dtxnet_image, dtype=torch.float32)[None]
        u = torch.as_tensor(np.asarray(sequences, np.float32))
        goal = torch.as_tensor(np.asarray(target, np.float32))
        with torch.no_grad():
            h0 = model.init_state(joints, image)
            o = model.rollout(h0.expand(len(u), -1), u).o[..., 0]
            loss = self.objective(goal, o)
        return o.numpy().astype(float), loss.numpy().astype(float)


@dataclass(frozen=True)
class Objective:
    """L_control as the config's planner minimises it (Eq. 5), one value a sequence (paper: quiet 1, tolerance 0)."""

    alpha: float
    quiet: float = 1.0
    tolerance: int = 0

    def __call__(self, target, o):
        return task_loss(target, o, self.alpha, dim=1, quiet=self.quiet, tolerance=self.tolerance)


def objective(cfg: Config) -> Objective:
    """The objective of the config's planner: `paper` keeps the paper's loss, `ready` its quiet and tolerance."""
    if cfg.planner.preset == "paper":
        return Objective(cfg.control.alpha)
    return Objective(cfg.control.alpha, cfg.planner.quiet, cfg.planner.tolerance)


def _check_alike(visitor: Trained, models: dict[str, PlannerObjective]) -> None:
    """ValueError unless every scored checkpoint perceives and runs as the visiting one: else o means another thing."""
    for name, m in models.items():
        if m.trained != visitor:
            raise ValueError(
                f"{name} was trained with other perception or rate ({m.trained.as_dict()}) than the visiting"
                f" default ({visitor.as_dict()}): its o and inputs would not match the branched states"
            )


def _shared(
    state: _State, oracle: np.ndarray, control: ControlConfig, rng: np.random.Generator
) -> tuple[list[str], np.ndarray]:
    """The candidates every checkpoint is scored on, u(0) = the applied command: oracle, constants, random."""
    T, lo, hi, motors = control.T_control, control.u_min, control.u_max, len(state.applied)
    levels = np.linspace(lo, hi, GRID)
    constants = np.array(list(itertools.product(levels, repeat=motors)))[:, None, :].repeat(T, axis=1)
    a, b = rng.uniform(lo, hi, (SWITCHES, 1, motors)), rng.uniform(lo, hi, (SWITCHES, 1, motors))
    switch = rng.integers(1, T, (SWITCHES, 1, 1))
    switches = np.where(np.arange(T)[None, :, None] < switch, a, b)
    perturbed = np.clip(state.plan.u_seq[None] + SIGMA * rng.standard_normal((PERTURBED, T, motors)), lo, hi)
    u = np.concatenate([oracle[None], constants, switches, perturbed])
    u[:, 0] = state.applied
    kinds = ["oracle"] + ["constant"] * len(constants) + ["switch"] * SWITCHES + ["perturbed"] * PERTURBED
    return kinds, u


def _branch(state: _State, seed: int, cfg: Config, visit: _Visit, models: dict[str, PlannerObjective]) -> Branch:
    """Score the shared candidates and each checkpoint's plan at one state, in the true world and under each model."""
    calibration, window, T = visit.trained.calibration, cfg.sound.window, cfg.control.T_control
    stream = seed * SEED_STRIDE + state.tick
    oracle = Oracle(
        state.world, cfg.control, SafetyConfig.of(cfg), calibration, window, OracleConfig(seed=stream), visit.delay
    ).step(state.world, state.audio, state.applied, state.horizon)
    rng = np.random.default_rng(stream)
    kinds, sequences = _shared(state, oracle.u_seq, cfg.control, rng)
    twin = _Twin(state, safety_for(cfg, visit.trained), calibration, window)
    true_o = np.array([twin.rollout(u) for u in sequences])
    scored = {name: _scored(model, state, state.plans[name], sequences, twin) for name, model in models.items()}
    measured = np.array(visit.measured[state.tick + 1 : state.tick + 1 + T], float)
    measured = np.pad(measured, (0, T - len(measured)), constant_values=np.nan)  # nan past the run's end
    return Branch(
        seed,
        state.tick,
        state.lead,
        np.array(state.obs.joints, float),
        state.horizon,
        state.applied,
        visit.measured[state.tick],
        measured,
        tuple(kinds),
        sequences,
        true_o,
        scored,
    )


def _scored(model: PlannerObjective, state: _State, plan: ControlStep, sequences: np.ndarray, twin: _Twin) -> Scored:
    """One checkpoint at one state: the shared sequences and its own plan (u(0) as applied) under its model."""
    as_sent = np.concatenate([sequences, plan.u_seq[None]])
    as_sent[-1, 0] = state.applied
    model_o, objective = model.score(state.obs, state.horizon, as_sent)
    return Scored(plan.u_seq, plan.loss, twin.rollout(as_sent[-1]), model_o, objective)


def branch_seed(cfg: Config, checkpoints: Sequence[str], seed: int, states: int) -> list[Branch]:
    """The branched states of one seed's visiting run, `states` of them (fewer if the run gives up), scored."""
    started = time.monotonic()
    visitor = dtxnet_policy(cfg, Checkpoint(cfg.daemon.model))
    models = {name: PlannerObjective(name, cfg) for name in checkpoints}
    _check_alike(visitor.trained, models)
    world = World(seed=seed)
    robot = world_robot(cfg, world, visitor.trained)
    robot.render = visitor.controller.needs_image or any(m.checkpoint.model.config.uses_image for m in models.values())
    rate = visitor.trained.rate
    brancher = _Brancher(visitor.controller, {n: m.planner for n, m in models.items()}, robot, rate)
    brancher.seed, brancher.wanted = seed, states
    visit = _Visit(visitor.trained, robot.delay)
    task = build_task(
        cfg,
        robot,
        LockstepClock(),
        Policy(brancher, visitor.trained, visitor.checkpoint),
        pattern=make_pattern("random", rate, seed),
        listeners=[lambda rec, obs: visit.measured.append(rec.measured)],
    )
    try:
        task.run(ticks=states * TICKS_PER_STATE + 300, stop=brancher.full)
        _say(f"rank seed {seed}: {len(brancher.states)} states in {len(visit.measured)} ticks ({_since(started)})")
        out = []
        for i, state in enumerate(brancher.states, 1):
            out.append(_branch(state, seed, cfg, visit, models))
            if i % 10 == 0 or i == len(brancher.states):
                _say(f"rank seed {seed}: {i}/{len(brancher.states)} states scored ({_since(started)})")
    finally:
        world.close()
    return out


def _say(line: str) -> None:
    """A progress line on stderr, at once (a worker's too)."""
    print(line, file=sys.stderr, flush=True)


def _since(started: float) -> str:
    """Seconds since `started`, for a progress line."""
    return f"{time.monotonic() - started:.0f} s"


def _seed_job(cfg: Config, checkpoints: Sequence[str], seed: int, states: int, threads: int) -> list[Branch]:
    """branch_seed on `threads` torch threads, as the daemon plans (more only spin on a small machine)."""
    torch.set_num_threads(threads)
    return branch_seed(cfg, checkpoints, seed, states)


def branch_all(cfg: Config, checkpoints: Sequence[str], seeds: Sequence[int], states: int, jobs: int) -> list[Branch]:
    """The branched states of every seed, in seed order; with jobs > 1 seeds run side by side in fresh processes."""
    threads = cfg.daemon.threads
    if jobs <= 1 or len(seeds) == 1:
        return [b for s in seeds for b in _seed_job(cfg, checkpoints, s, states, threads)]
    # spawn, not fork: the parent may hold an OpenGL context and torch's threads
    with ProcessPoolExecutor(min(jobs, len(seeds)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_seed_job, cfg, checkpoints, s, states, threads) for s in seeds]
        return [b for f in futures for b in f.result()]


# -- metrics --------------------------------------------------------------------------------


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks from 1, ties sharing their mean (scipy.stats is a slow import: only where ranks are taken)."""
    from scipy.stats import rankdata

    return rankdata(x)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation, ties sharing their mean rank; nan where either side is constant."""
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(np.corrcoef(_ranks(a), _ranks(b))[0, 1])


def auc(score: np.ndarray, good: np.ndarray) -> float:
    """P(a good candidate scores above a bad one), ties counting half; nan unless both kinds are present."""
    good = np.asarray(good, bool)
    n_good, n_bad = int(good.sum()), int((~good).sum())
    if not n_good or not n_bad:
        return math.nan
    ranks = _ranks(score)
    return float((ranks[good].sum() - n_good * (n_good + 1) / 2) / (n_good * n_bad))


def good_sequences(true_o: np.ndarray, target: np.ndarray, lead: int, near: int = NEAR) -> np.ndarray:
    """Per candidate: whether its true o reaches GOOD x the asked o within `near` ticks of the target tick."""
    j = lead - 1
    window = true_o[:, max(j - near, 0) : j + near + 1]
    return window.max(axis=1) >= GOOD * target[j]


def state_metrics(branch: Branch, name: str, goal: Objective) -> dict:
    """One checkpoint's ranking figures at one state, from the true and the predicted o of its candidates."""
    true_o, model_o, objective = branch.candidates(name)
    true_objective = goal(branch.target, true_o)
    j = branch.lead - 1
    good = good_sequences(true_o, branch.target, branch.lead)
    exact = good_sequences(true_o, branch.target, branch.lead, near=0)
    pick = int(np.argmin(objective))
    return {
        "objective_rank_corr": spearman(objective, true_objective),
        "objective_auc": auc(-objective, good),
        "o_rank_corr": spearman(model_o[:, j], true_o[:, j]),
        "o_auc": auc(model_o[:, j], good),
        "objective_auc_exact_tick": auc(-objective, exact),
        "true_objective_auc": auc(-true_objective, good),  # what a perfect model's objective would reach
        "o_auc_exact_tick": auc(model_o[:, j], exact),
        "good_share": float(good.mean()),
        "plan_good": bool(good[-1]),
        "pick_good": bool(good[pick]),
        "any_good": bool(good.any()),
        "oracle_good": bool(good[branch.kinds.index("oracle")]),
        "plan_true_objective": float(true_objective[-1]),
        "pick_true_objective": float(true_objective[pick]),
        "best_true_objective": float(true_objective.min()),
    }


def summarise(branches: Sequence[Branch], name: str, goal: Objective) -> dict:
    """One checkpoint's figures over the states: the mean of each state's, its standard error, how many define it."""
    rows = [state_metrics(b, name, goal) for b in branches]
    out: dict = {}
    for key in rows[0]:
        values = np.array([r[key] for r in rows], float)
        ok = values[np.isfinite(values)]
        out[key] = float(ok.mean()) if len(ok) else math.nan
        out[f"{key}_sem"] = float(ok.std(ddof=1) / math.sqrt(len(ok))) if len(ok) > 1 else math.nan
        out[f"{key}_states"] = len(ok)
    return out


# -- the benchmark as a whole ---------------------------------------------------------------


def rank(cfg: Config, checkpoints: Sequence[str], seeds: Sequence[int], states: int, jobs: int = 1) -> dict:
    """Every checkpoint's ranking figures on the same branched states of `seeds` (`states` per seed): the document."""
    if not checkpoints or states < 1 or not seeds:
        raise ValueError(f"ranking needs a checkpoint, a seed and states >= 1, got {checkpoints}, {seeds}, {states}")
    checkpoints = list(dict.fromkeys(str(c) for c in checkpoints))
    started = time.monotonic()
    branches = branch_all(cfg, checkpoints, seeds, states, jobs)
    if not branches:
        raise ValueError(f"the visiting runs of seeds {list(seeds)} came to no state 1-6 ticks before a target")
    goal = objective(cfg)
    doc = {
        "seeds": list(seeds),
        "states_per_seed": states,
        "states": len(branches),
        "candidates_per_state": len(branches[0].kinds) + 1,
        "candidates": {k: branches[0].kinds.count(k) for k in dict.fromkeys(branches[0].kinds)} | {"plan": 1},
        "visiting": {"model": str(cfg.daemon.model), "planner": dataclasses.asdict(cfg.planner), "targets": "random"},
        "good": f"true o >= {GOOD:g} x the asked o within +-{NEAR} tick of the target tick",
        "objective": dataclasses.asdict(goal),
        "checkpoints": {name: {"sha256": file_hash(name), **summarise(branches, name, goal)} for name in checkpoints},
        "missed": _missed(branches, checkpoints, goal),
        "per_state": [_row(b, checkpoints, goal) for b in branches],
        "wall_s": time.monotonic() - started,
        "jobs": jobs,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=list)),
        "versions": versions(),
    }
    return _no_nan(doc)


def _no_nan(x):
    """x with every nan (a figure no state defines) as None, which JSON can hold."""
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    return None if isinstance(x, float) and math.isnan(x) else x


def _missed(branches: Sequence[Branch], checkpoints: Sequence[str], goal: Objective) -> dict:
    """The figures on the states whose target the visiting run missed (the outside probe's states)."""
    missed = [b for b in branches if b.missed]
    return {
        "states": len(missed),
        "checkpoints": {n: summarise(missed, n, goal) for n in checkpoints} if missed else {},
    }


def _row(b: Branch, checkpoints: Sequence[str], goal: Objective) -> dict:
    """One state's line of the document: where it is, and each checkpoint's figures there."""
    return {
        "seed": b.seed,
        "tick": b.tick,
        "lead": b.lead,
        "asked": float(b.target[b.lead - 1]),
        "missed": b.missed,
        "by_checkpoint": {n: state_metrics(b, n, goal) for n in checkpoints},
    }


FIGURES = (
    ("objective_rank_corr", "rank corr, objective"),
    ("objective_auc", "AUC, objective"),
    ("o_rank_corr", "rank corr, o on the target tick"),
    ("o_auc", "AUC, o on the target tick"),
    ("true_objective_auc", "AUC, the true objective"),
    ("plan_good", "plan truly good"),
    ("pick_good", "model's pick truly good"),
    ("oracle_good", "oracle's plan truly good"),
)


def table(doc: dict) -> str:
    """The figures of each checkpoint, one column each, as Markdown."""
    names = list(doc["checkpoints"])
    lines = [
        f"{doc['states']} states (seeds {doc['seeds']}), {doc['candidates_per_state']} candidates each;"
        f" good: {doc['good']}; mean ± standard error over the states (states that define it)",
        "",
        "| figure | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key, label in FIGURES:
        lines.append(f"| {label} | " + " | ".join(_cell(doc["checkpoints"][n], key) for n in names) + " |")
    return "\n".join(lines) + "\n"


def _cell(figures: dict, key: str) -> str:
    """A figure with its standard error over states and, in brackets, the states that define it."""
    value, sem, states = figures[key], figures[f"{key}_sem"], figures[f"{key}_states"]
    if value is None:
        return f"n/a ({states})"
    return f"{value:.3f}" + ("" if sem is None else f" ± {sem:.3f}") + f" ({states})"
