"""The ranking benchmark: branches that replay the true world, the planner's own objective, figures from the data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dtxd import assets
from dtxd.config import Config
from dtxd.control.build import Policy, build_task, dtxnet_policy, world_robot
from dtxd.control.task import LockstepClock
from dtxd.control.timeline import make_pattern
from dtxd.dataset import open_run
from dtxd.dtxnet.checkpoint import Checkpoint
from dtxd.dtxnet.control import ControlStep, DTXNetController
from dtxd.dtxnet.data import split_windows
from dtxd.experiments import counterfactual, ranking
from dtxd.perception.task import onsets, task_loss
from dtxd.sim.world import World

pytestmark = pytest.mark.batch  # lockstep and computation only: no clock, no time bound

DEFAULT = str(assets.path(assets.DEFAULT_MODEL))
PAPER_1 = str(assets.models() / "dtxnet-1-.pt")
STATES = 5


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread, as the daemon and the benchmark plan: two spin against each other on a busy 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return Config()


@pytest.fixture(scope="module")
def branches(cfg: Config) -> list[ranking.Branch]:
    return ranking.branch_seed(cfg, [DEFAULT, PAPER_1], seed=0, states=STATES)


class _OpenLoop:
    """The default controller until tick k, then `plan` sent open loop: u(i + 1) at tick k + i."""

    name, needs_image = "open loop", False

    def __init__(self, inner, k: int, plan: np.ndarray, rate: float) -> None:
        self.inner, self.k, self.plan, self.rate = inner, k, plan, rate

    def reset(self) -> None:
        self.inner.reset()

    def step(self, obs, horizon, applied) -> ControlStep:
        i = round(obs.t * self.rate) - self.k
        if i < 0:
            return self.inner.step(obs, horizon, applied)
        u = self.plan[min(i + 1, len(self.plan) - 1)]
        return ControlStep(u, self.plan, np.zeros(len(self.plan)), math.nan, 0.0, self.plan[None], self.plan[None])


def _measured_with(cfg: Config, controller_of, ticks: int) -> list[float]:
    """o of every tick of seed 0's Random run of the default, its controller wrapped by `controller_of`."""
    policy = dtxnet_policy(cfg, Checkpoint(DEFAULT))
    world = World(seed=0)
    robot = world_robot(cfg, world, policy.trained, render=False)
    policy = Policy(controller_of(policy.controller, policy.trained.rate), policy.trained, policy.checkpoint)
    measured: list[float] = []
    task = build_task(cfg, robot, LockstepClock(), policy, pattern=make_pattern("random", policy.trained.rate, 0))
    task.listeners.append(lambda rec, obs: measured.append(rec.measured))
    task.run(ticks=ticks)
    world.close()
    return measured


def test_states_lie_1_to_6_ticks_before_their_target_with_the_planned_candidates(branches) -> None:
    assert len(branches) == STATES
    for b in branches:
        assert b.lead in ranking.LEADS and b.tick >= ranking.WARM_UP
        assert ranking.first_lead(b.target) == b.lead and b.target[b.lead - 1] > 0
        assert np.all(b.sequences[:, 0] == b.applied)  # u(0) is the command being applied, for every candidate
        assert b.kinds.count("constant") == ranking.GRID**2 and b.kinds[0] == "oracle"
        assert np.all(np.abs(b.sequences) <= 0.3 + 1e-12)


def test_a_plan_scored_in_the_branch_is_what_the_unbranched_world_does_with_it(cfg, branches) -> None:
    b = branches[-1]
    plan = b.scored[DEFAULT].plan
    assert b.missed == (not any(abs(h - (b.lead - 1)) <= 1 for h in onsets(b.measured, before=b.o_now)))
    # The run sent u(1) of this plan: o(1) and o(2) are what the run itself measured.
    np.testing.assert_array_equal(b.scored[DEFAULT].plan_true_o[:2], b.measured[:2])
    # The same run again, the plan sent open loop from the branched tick on: every o of the horizon.
    T = len(plan)
    measured = _measured_with(cfg, lambda inner, rate: _OpenLoop(inner, b.tick, plan, rate), b.tick + T + 1)
    np.testing.assert_array_equal(b.scored[DEFAULT].plan_true_o, measured[b.tick + 1 : b.tick + 1 + T])


def test_the_model_objective_is_what_the_planner_minimises(cfg) -> None:
    policy = dtxnet_policy(cfg, Checkpoint(DEFAULT))
    world = World(seed=0)
    robot = world_robot(cfg, world, policy.trained, render=False)
    robot.write(np.array([0.2, -0.1]))
    obs = robot.read(1.0 / policy.trained.rate)
    target = np.zeros(cfg.control.T_control)
    target[2] = 1.2
    plan = DTXNetController(Checkpoint(DEFAULT), cfg.control, cfg.planner.quiet).step(obs.joints, None, target)
    o, objective = ranking.PlannerObjective(DEFAULT, cfg).score(obs, target, plan.u_seq[None])
    np.testing.assert_allclose(o[0], plan.o_pred, atol=1e-5)
    assert objective[0] == pytest.approx(plan.loss, rel=1e-5)
    world.close()


def test_every_checkpoint_meets_the_same_states_and_its_own_plan(cfg, branches) -> None:
    alone = ranking.branch_seed(cfg, [PAPER_1], seed=0, states=2)
    for a, b in zip(alone, branches, strict=False):
        assert (a.tick, a.lead) == (b.tick, b.lead)
        np.testing.assert_array_equal(a.true_o, b.true_o)
        np.testing.assert_array_equal(a.scored[PAPER_1].model_objective, b.scored[PAPER_1].model_objective)
    assert any(not np.array_equal(b.scored[DEFAULT].plan, b.scored[PAPER_1].plan) for b in branches)


def test_the_oracle_plans_better_in_the_true_world_than_silence(cfg, branches) -> None:
    quiet = ranking.objective(cfg).quiet
    silent = [i for i, u in enumerate(branches[0].sequences) if not np.any(u[1:])]
    assert len(silent) == 1
    oracle = [float(task_loss(b.target, b.true_o[0], quiet=quiet)) for b in branches]
    silence = [float(task_loss(b.target, b.true_o[silent[0]], quiet=quiet)) for b in branches]
    # Its own objective (the paper's quiet 1 and a pull to the start pose) can rank a state's pair the other way.
    assert np.mean(oracle) < np.mean(silence)


def _pairwise_auc(score: np.ndarray, good: np.ndarray) -> float:
    wins = [(g > b) + 0.5 * (g == b) for g in score[good] for b in score[~good]]
    return float(np.mean(wins)) if wins else math.nan


def test_the_figures_are_computed_from_the_candidates_and_in_range(cfg, branches) -> None:
    from scipy.stats import spearmanr  # here, not at the top: every xdist worker imports the test files

    goal = ranking.objective(cfg)
    alpha, quiet = cfg.control.alpha, cfg.planner.quiet
    for b in branches:
        true_o, model_o, objective = b.candidates(DEFAULT)
        m = ranking.state_metrics(b, DEFAULT, goal)
        true_objective = task_loss(b.target, true_o, alpha, dim=1, quiet=quiet)
        assert m["objective_rank_corr"] == pytest.approx(spearmanr(objective, true_objective).statistic, nan_ok=True)
        good = ranking.good_sequences(true_o, b.target, b.lead)
        j = b.lead - 1
        assert good.tolist() == [max(o[max(j - 1, 0) : j + 2]) >= 0.5 * b.target[j] for o in true_o]
        assert m["objective_auc"] == pytest.approx(_pairwise_auc(-objective, good), nan_ok=True)
        assert m["o_auc"] == pytest.approx(_pairwise_auc(model_o[:, j], good), nan_ok=True)
        assert m["true_objective_auc"] == pytest.approx(_pairwise_auc(-true_objective, good), nan_ok=True)
        assert m["best_true_objective"] <= min(m["plan_true_objective"], m["pick_true_objective"])
    s = ranking.summarise(branches, DEFAULT, goal)
    assert s["objective_rank_corr_states"] == STATES
    for key in ("objective_rank_corr", "o_rank_corr"):
        assert -1 <= s[key] <= 1 or s[f"{key}_states"] == 0
    for key in ("objective_auc", "o_auc", "true_objective_auc", "plan_good", "pick_good", "good_share"):
        assert 0 <= s[key] <= 1 or s[f"{key}_states"] == 0


def test_auc_and_spearman_on_known_values() -> None:
    good = np.array([True, False, False, True])
    assert ranking.auc(np.array([3.0, 1.0, 2.0, 4.0]), good) == 1.0
    assert ranking.auc(np.array([1.0, 1.0, 1.0, 1.0]), good) == 0.5
    assert math.isnan(ranking.auc(np.ones(3), np.ones(3, bool)))
    assert ranking.spearman(np.array([1.0, 2, 3]), np.array([10.0, 30, 20])) == pytest.approx(0.5)
    assert math.isnan(ranking.spearman(np.ones(3), np.arange(3.0)))


def test_dtxd_rank_writes_the_document_and_prints_the_table(tmp_path: Path, capsys) -> None:
    from dtxd.cli import main

    out = tmp_path / "rank.json"
    assert main(["rank", PAPER_1, "--seeds", "1", "--states", "2", "--jobs", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["states"] == 2 and doc["seeds"] == [0] and doc["versions"]["torch"]
    assert set(doc["checkpoints"]) == {PAPER_1} and len(doc["per_state"]) == 2
    assert doc["missed"]["states"] == sum(row["missed"] for row in doc["per_state"])
    assert "AUC, objective" in capsys.readouterr().out


def test_an_image_checkpoint_is_scored_on_the_rendered_states(cfg) -> None:
    (b,) = ranking.branch_seed(cfg, [str(assets.models() / "dtxnet-3+.pt")], seed=0, states=1)
    (s,) = b.scored.values()
    assert s.model_o.shape == (len(b.kinds) + 1, cfg.control.T_control) and np.all(np.isfinite(s.model_objective))


@pytest.mark.slow
def test_the_benchmark_compares_the_default_and_the_paper_1_on_the_same_states() -> None:
    from benchmarks import ranking as bench

    r = bench.run(quick=True)
    assert r["states"] == bench.QUICK_STATES and r["seeds"] == list(bench.QUICK_SEEDS)
    assert set(r["checkpoints"]) == {"default", "paper 1-"}
    assert r["checkpoints"]["default"]["path"] == DEFAULT and "per_state" not in r
    assert r["config"]["planner"]["preset"] == "ready" and r["candidates_per_state"] == 51


def test_counterfactual_windows_are_each_states_candidates_as_training_rows(branches, lockstep_run) -> None:
    cf = counterfactual.windows_of(branches, DEFAULT)
    per_state = len(branches[0].kinds) + 1  # the shared candidates and the visiting plan
    assert len(cf["u"]) == len(cf["o"]) == per_state * len(branches)
    w = split_windows([open_run(lockstep_run)], 8, Checkpoint(DEFAULT).calibration, 0.6)
    both = counterfactual.with_counterfactuals(w, cf)
    np.testing.assert_array_equal(both.val, w.val)  # validation stays on the datasets alone
    np.testing.assert_array_equal(both.train[: len(w.train)], w.train)
    b = both.batch(both.train[len(w.train) :])
    np.testing.assert_allclose(b["joints"].numpy(), w.normalisation.apply(cf["joints"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b["u"].numpy(), cf["u"], atol=1e-7)
    np.testing.assert_allclose(b["target_o"][..., 0].numpy(), cf["o"], atol=1e-7)
    first = branches[0]
    np.testing.assert_array_equal(cf["joints"][0], first.joints)
    np.testing.assert_array_equal(cf["o"][per_state - 1], first.scored[DEFAULT].plan_true_o)
    assert np.all(cf["u"][:, 0] == np.repeat([x.applied for x in branches], per_state, axis=0))  # u(0) as applied


def test_counterfactual_training_refuses_a_type_that_needs_more_than_o(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="1- only"):
        counterfactual.train_with(assets.models() / "dtxnet-3+.pt", tmp_path / "w.npz", [], tmp_path / "m.pt", None)
