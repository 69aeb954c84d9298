"""LQR-FLM's sampled line search: its candidates are the same step at larger KL bounds, the
cheapest noiseless rollout is kept, every trial is counted and saved, and a run with it resumes
exactly."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gpskit.algorithms.lqr_flm import LQRFLMConfig, LQRFLM, choose, init_state, iteration, line_search_candidates
from gpskit.cli import main
from gpskit.experiment.runner import sample_seeds
from gpskit.experiment.storage import read_csv
from gpskit.sampling import Sampler
from gpskit.tasks.toy import PointMass
from gpskit.trajopt import init_pd
from gpskit.trajopt.kl import trajectory_kl
from gpskit.trajopt.lqr import forward_pass

TIMING = ("time_sampling", "time_update")


def _updated(cfg: LQRFLMConfig, seed: int = 0, limits=None):
    """A point-mass LQR-FLM state after one update, and its task."""
    task = PointMass()
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, kp=2.0, kd=0.5, init_var=1.0)
    state = init_state(cfg, [ctrl], seed)
    batch = Sampler(PointMass).sample(ctrl, 0, sample_seeds(seed, 0, 0, 5))
    new, row = iteration(cfg, state, [batch], [task.cost], limits)
    return task, new, row


def test_off_by_default_and_the_runner_gets_no_candidates():
    cfg = LQRFLMConfig()
    assert cfg.line_search_mults == ()
    task, state, _ = _updated(cfg)
    assert LQRFLM(cfg, task).candidates(state) is None


def test_multipliers_are_separated_by_commas_or_spaces():
    assert LQRFLMConfig(line_search=" 4, 16 64 ").line_search_mults == (4.0, 16.0, 64.0)
    assert LQRFLMConfig(line_search="4,16").line_search_mults == LQRFLMConfig(line_search="4 16").line_search_mults


@pytest.mark.parametrize("text", ["4,x", "4;16", "0", "-2", "inf", "nan", 4])
def test_bad_multipliers_name_the_field(text):
    with pytest.raises(ValueError, match="^line_search: "):
        LQRFLMConfig(line_search=text)


def test_the_candidates_are_the_step_itself_at_larger_bounds():
    """At multiple 1 the candidate is the step as taken (to the eta search's tolerance); at the
    larger multiples each meets its own, larger KL bound, so the steps move further from the
    controller that drew the batch."""
    cfg = LQRFLMConfig(line_search="1,4,16")
    task, state, _ = _updated(cfg)
    cs = state.conditions[0]
    assert cs.step_taken > 0
    cands = line_search_candidates(cfg, cs)
    assert [c.step_taken for c in cands] == pytest.approx([cs.step_taken, 4 * cs.step_taken, 16 * cs.step_taken])
    same = cands[0].controller
    np.testing.assert_allclose(same.k, cs.controller.k, rtol=1e-3, atol=1e-3 * np.abs(cs.controller.k).max())
    kls = [trajectory_kl(c.controller, cs.prev_controller, *forward_pass(c.controller, cs.prev_dynamics))
           for c in cands]
    for c, kl in zip(cands, kls):
        bound = cfg.step.bound(task.T, c.step_taken)
        assert kl <= 1.1 * bound
    assert kls[0] < kls[1] < kls[2]
    # Everything else the step keeps is the step's own: the models, the adaptive multiplier.
    for c in cands:
        assert c.prev_dynamics is cs.prev_dynamics and c.prev_controller is cs.prev_controller
        assert c.step_mult == cs.step_mult


def test_no_candidates_without_a_step_or_after_a_mostly_in_batch():
    cfg = LQRFLMConfig(line_search="4")
    task, state, _ = _updated(cfg)
    cs = state.conditions[0]
    assert not cs.mostly_in and len(line_search_candidates(cfg, cs)) == 1
    assert line_search_candidates(cfg, replace(cs, step_taken=0.0)) == []
    assert line_search_candidates(cfg, replace(cs, prev_dynamics=None)) == []
    assert line_search_candidates(cfg, replace(cs, mostly_in=True)) == []


def test_an_update_records_whether_its_batch_was_mostly_in():
    from gpskit.algorithms.lqr_flm import update_condition

    cfg = LQRFLMConfig(line_search="4")
    task, state, _ = _updated(cfg)
    batch = Sampler(PointMass).sample(state.conditions[0].controller, 0, [1, 2, 3, 4, 5])
    for hits, want in (([1, 1, 1, 0, 0], True), ([1, 1, 0, 0, 0], False)):      # solved_share 0.6
        marked = replace(batch, success=np.array(hits, dtype=bool))
        new, info = update_condition(cfg, replace(state.conditions[0], best=None), marked, task.cost, None)
        assert new.mostly_in is want and not info["fallback"]


def test_the_candidates_keep_the_action_limits():
    """With action limits on, each candidate is the limited step (at multiple 1: the step as
    taken), and without the limits none can be made."""
    step = replace(LQRFLMConfig().step, action_limits=True)
    cfg = LQRFLMConfig(step=step, line_search="1")
    task = PointMass()
    limits = (task.action_low, task.action_high)
    _, state, _ = _updated(cfg, limits=limits)
    cs = state.conditions[0]
    same = line_search_candidates(cfg, cs, limits)[0].controller
    np.testing.assert_allclose(same.k, cs.controller.k, rtol=1e-3, atol=1e-3 * np.abs(cs.controller.k).max())
    with pytest.raises(ValueError, match="^limits: "):
        line_search_candidates(cfg, cs)


def test_choose_keeps_the_cheapest_counts_every_trial_and_skips_what_went_unstable():
    cfg = LQRFLMConfig(line_search="4,16")
    task, state, row = _updated(cfg)
    cs = state.conditions[0]
    cands = [cs, *line_search_candidates(cfg, cs)]
    picked, info = choose(state, [cands], [[3.0, 1.0, 2.0]])
    assert picked.conditions[0] is cands[1]
    assert info == {"samples": state.samples + 3, "line_search": pytest.approx(4.0)}
    assert picked.samples == state.samples + 3
    # An unstable trial (inf) or a non-finite cost never wins; ties go to the step itself.
    assert choose(state, [cands], [[2.0, float("nan"), float("-inf")]])[0].conditions[0] is cs
    assert choose(state, [cands], [[1.0, 1.0, 5.0]])[0].conditions[0] is cs
    assert choose(state, [cands], [[float("inf")] * 3])[0].conditions[0] is cs
    # A condition with no candidates is kept and adds no samples.
    kept, info = choose(state, [[]], [[]])
    assert kept.conditions[0] is cs and info["samples"] == state.samples and info["line_search"] == 1.0
    with pytest.raises(ValueError, match="^trial_costs: expected one per candidate"):
        choose(state, [cands], [[1.0]])
    with pytest.raises(ValueError, match="^candidates, trial_costs: expected one list per condition"):
        choose(state, [cands, cands], [[1.0] * 3])


class _NanActor:
    def act(self, t, x, noise):
        return np.full(1, np.nan)


def test_a_trial_that_goes_unstable_is_none():
    s = Sampler(PointMass)
    assert s.trial(_NanActor(), 0) is None
    task = PointMass()
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, kp=2.0, kd=0.5, init_var=1.0)
    tr = s.trial(ctrl, 0)
    np.testing.assert_array_equal(tr.X, s.sample(ctrl, 0, [5], noisy=False).X[0])


def test_a_run_with_the_line_search_counts_saves_and_resumes_exactly(tmp_path):
    args = ["--samples", "3", "--seed", "2", "--line-search", "4,16"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["--quiet", "train", "pointmass", "--iterations", "4", "--out", str(full), *args]) == 0
    rows = read_csv(full / "metrics.csv")
    # Three trials (the step, 4x, 16x) per iteration beside the 3 rollouts, on the one condition,
    # but after a fallback, which takes no step.
    steps = np.diff([0] + [int(r["samples"]) for r in rows])
    assert set(steps) <= {3, 6} and 6 in steps
    assert all(float(r["line_search"]) in (1.0, 4.0, 16.0) for r in rows)
    with np.load(full / "samples" / "iter_0000.npz") as z:
        assert z["trial0/X"].shape[0] == 3 and z["cond0/X"].shape[0] == 3
        assert list(z["trial0/candidate"]) == [0, 1, 2] and set(z["trial0/seeds"]) == {-1}
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--out", str(part), *args]) == 0
    assert main(["--quiet", "resume", str(part), "--iterations", "4"]) == 0

    def strip(rs):
        return [{k: v for k, v in r.items() if k not in TIMING} for r in rs]

    assert strip(read_csv(part / "metrics.csv")) == strip(rows)


def test_the_adapter_scores_trials_by_the_task_cost_and_an_unstable_one_loses():
    cfg = LQRFLMConfig(line_search="4,16")
    task, state, _ = _updated(cfg)
    algo = LQRFLM(cfg, task)
    plan = algo.candidates(state)
    assert [c for _, c in plan[0]][0] is state.conditions[0] and len(plan[0]) == 3
    s = Sampler(PointMass)
    trials = [[s.trial(actor, 0) for actor, _ in plan[0]]]
    costs = [float(task.cost.evaluate(t.X, t.U).sum()) for t in trials[0]]
    picked, _ = algo.choose(state, plan, trials)
    assert picked.conditions[0] is plan[0][int(np.argmin(costs))][1]
    best = int(np.argmin(costs))
    trials[0][best] = None
    rest = [i for i in range(3) if i != best]
    picked, _ = algo.choose(state, plan, trials)
    assert picked.conditions[0] is plan[0][min(rest, key=lambda i: costs[i])][1]


def test_trials_that_go_unstable_are_counted_as_failed_rollouts_and_not_saved(tmp_path, monkeypatch):
    from gpskit import sampling

    real, calls = sampling.Sampler.trial, []

    def every_other_unstable(self, actor, condition):
        calls.append(condition)
        return None if len(calls) % 2 == 0 else real(self, actor, condition)

    monkeypatch.setattr(sampling.Sampler, "trial", every_other_unstable)
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d), "--samples", "3",
                 "--line-search", "4,16,64"]) == 0
    row = read_csv(d / "metrics.csv")[0]
    assert len(calls) == 4 and int(row["failed_rollouts"]) == 2
    assert int(row["samples"]) == 3 + 4       # an unstable trial is still a rollout drawn
    with np.load(d / "samples" / "iter_0000.npz") as z:
        assert list(z["trial0/candidate"]) == [0, 2]      # the second and fourth calls went unstable
