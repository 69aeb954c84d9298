"""The trajectory step shared by LQR-FLM, GPS and MDGPS: its config, bound, failure contract and
step adaptation, and how its settings appear in config.json and on the command line."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from helpers import explosive_dynamics, random_controller, random_cost, random_dynamics, random_problem

from gpskit.algorithms.gps import GPSConfig, PolicyFitConfig
from gpskit.algorithms.lqr_flm import LQRFLMConfig
from gpskit.algorithms.mdgps import MDGPSConfig
from gpskit.cli import _build_config, _parser, main
from gpskit.dynamics import DynamicsConfig
from gpskit.experiment.config import RunConfig, config_digest, from_dict, to_dict
from gpskit.experiment.storage import load_npz, read_csv, save_npz
from gpskit.trajopt import (BestController, EtaSearchError, judge_batch, StepAdaptation, TrajectoryStepConfig, adapt_step_mult, expected_cost,
                            forward_pass, kl_constrained_update, trajectory_step)
from gpskit.types import LinearGaussianDynamics

DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize("kw, field", [
    ({"kl_step": 0.0}, "kl_step"), ({"kl_step": float("nan")}, "kl_step"), ({"min_step_mult": -1.0}, "min_step_mult"),
    ({"max_step_mult": True}, "max_step_mult"), ({"min_step_mult": 3.0, "max_step_mult": 2.0}, "min_step_mult"),
    ({"kl_tolerance": 1.0}, "kl_tolerance"), ({"init_eta": 0}, "init_eta"), ({"adaptive_step": 1}, "adaptive_step"),
    ({"action_limits": "yes"}, "action_limits"), ({"exploration_decay": 0.0}, "exploration_decay"),
    ({"exploration_decay": 1.5}, "exploration_decay"), ({"actual_improvement": "paper"}, "actual_improvement"),
    ({"cost_hessian": "gn"}, "cost_hessian"), ({"solved_share": 0.0}, "solved_share"),
    ({"solved_share": 1.5}, "solved_share"), ({"solved_below_floor": "yes"}, "solved_below_floor")])
def test_step_config_names_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}: ") as err:
        TrajectoryStepConfig(**kw)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("kw, field", [
    ({"regularization": -1e-6}, "regularization"), ({"prior": "vbgmm"}, "prior"),
    ({"prior_max_clusters": 0}, "prior_max_clusters"), ({"prior_min_points": 2.5}, "prior_min_points"),
    ({"prior_max_trajectories": 0}, "prior_max_trajectories"), ({"prior_strength": 0.0}, "prior_strength")])
def test_dynamics_config_names_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}: "):
        DynamicsConfig(**kw)


def test_the_bound_is_kl_step_times_horizon_times_multiplier():
    rng = np.random.default_rng(0)
    T, dX, dU = 12, 4, 2
    dyn, cost, prev = random_problem(rng, T, dX, dU)
    cfg = TrajectoryStepConfig(kl_step=0.25)
    assert cfg.bound(T, 0.5) == 0.25 * T * 0.5
    res = trajectory_step(cfg, dyn, cost, prev, step_mult=0.5, eta=2.0)
    assert res.kl_bound == 0.25 * T * 0.5 and res.converged and abs(res.kl - res.kl_bound) <= 0.1 * res.kl_bound
    ref = kl_constrained_update(dyn, cost, prev, 0.25 * T * 0.5, eta0=2.0)
    np.testing.assert_array_equal(res.controller.K, ref.controller.K)
    # The policy term with lambda = 0 is the plain step.
    pol = random_controller(rng, T, dX, dU)
    got = trajectory_step(cfg, dyn, cost, prev, 0.5, 2.0, policy_term=(pol, 0.0))
    np.testing.assert_allclose(got.controller.K, ref.controller.K, atol=1e-10)


def test_the_step_needs_the_limits_it_is_told_to_keep():
    rng = np.random.default_rng(1)
    T, dX, dU = 15, 4, 2
    dyn, cost, prev = random_problem(rng, T, dX, dU)
    cfg = TrajectoryStepConfig(kl_step=20.0 / T, action_limits=True)
    with pytest.raises(ValueError, match="^limits: action_limits = true"):
        trajectory_step(cfg, dyn, cost, prev, 1.0, 1.0)
    mu, _ = forward_pass(prev, dyn)
    bound = 1.05 * np.abs(np.einsum("tux,tx->tu", prev.K, mu[:, :dX]) + prev.k).max()
    limits = (np.full(dU, -bound), np.full(dU, bound))
    # Both forms of the step keep the mean action at the previous controller's nominal states in the box.
    for term in (None, (random_controller(rng, T, dX, dU), 1.0)):
        res = trajectory_step(cfg, dyn, cost, prev, 1.0, 1.0, policy_term=term, limits=limits)
        u = np.einsum("tux,tx->tu", res.controller.K, mu[:, :dX]) + res.controller.k
        assert np.all(np.abs(u) <= bound + 1e-9)
        # Without action_limits the limits are ignored.
        free = trajectory_step(TrajectoryStepConfig(kl_step=20.0 / T), dyn, cost, prev, 1.0, 1.0, term, limits)
        u = np.einsum("tux,tx->tu", free.controller.K, mu[:, :dX]) + free.controller.k
        assert np.abs(u).max() > bound


def test_one_failure_contract_for_both_forms_of_the_step():
    """Explosive dynamics: no eta meets a small bound. Both forms raise EtaSearchError with what
    the caller needs for its fallback; neither picks one itself."""
    rng = np.random.default_rng(3)
    T, dX, dU = 40, 3, 2
    dyn = explosive_dynamics(rng, T, dX, dU)
    cost, prev = random_cost(rng, T, dX, dU), random_controller(rng, T, dX, dU)
    cfg = TrajectoryStepConfig(kl_step=1e-4)
    for term in (None, (random_controller(rng, T, dX, dU), 1.0)):
        with pytest.raises(EtaSearchError, match="no eta") as err:
            trajectory_step(cfg, dyn, cost, prev, 0.5, 1.0, policy_term=term)
        assert err.value.kl_bound == cfg.bound(T, 0.5) and err.value.evaluations > 0


def test_step_adaptation():
    rng = np.random.default_rng(4)
    T, dX, dU = 10, 3, 2
    old_dyn, old_cost, before = random_problem(rng, T, dX, dU)
    new_dyn, new_cost = random_dynamics(rng, T, dX, dU), random_cost(rng, T, dX, dU)
    after, other = random_controller(rng, T, dX, dU), random_controller(rng, T, dX, dU)
    cfg = TrajectoryStepConfig(min_step_mult=0.2, max_step_mult=3.0)
    prev, new = (old_dyn, old_cost), (new_dyn, new_cost)
    # No previous step, or adaptation off: the multiplier stays.
    assert adapt_step_mult(cfg, 0.7, (None, None), new, None, after) == 0.7
    assert adapt_step_mult(TrajectoryStepConfig(adaptive_step=False), 0.7, prev, new, before, after) == 0.7
    want = StepAdaptation(mult_min=0.2, mult_max=3.0).update(
        0.7, expected_cost(before, *prev), expected_cost(after, *prev), expected_cost(after, *new))
    assert adapt_step_mult(cfg, 0.7, prev, new, before, after) == want
    # MDGPS judges another controller (the new linearised policy) under the new models.
    want = StepAdaptation(mult_min=0.2, mult_max=3.0).update(
        0.7, expected_cost(before, *prev), expected_cost(after, *prev), expected_cost(other, *new))
    assert adapt_step_mult(cfg, 0.7, prev, new, before, after, measured=other) == want
    assert 0.2 <= want <= 3.0
    # Under the new model alone: the actual cost is prev minus what the new model sees gained.
    one = TrajectoryStepConfig(min_step_mult=0.2, max_step_mult=3.0, actual_improvement="new-model")
    prev_cost = expected_cost(before, *prev)
    want = StepAdaptation(mult_min=0.2, mult_max=3.0).update(
        0.7, prev_cost, expected_cost(after, *prev),
        prev_cost - (expected_cost(before, *new) - expected_cost(other, *new)))
    assert adapt_step_mult(one, 0.7, prev, new, before, after, measured=other) == want


def test_step_adaptation_takes_a_known_previous_cost_and_hands_back_the_measured_one():
    rng = np.random.default_rng(5)
    T, dX, dU = 10, 3, 2
    old_dyn, old_cost, before = random_problem(rng, T, dX, dU)
    new_dyn, new_cost = random_dynamics(rng, T, dX, dU), random_cost(rng, T, dX, dU)
    after = random_controller(rng, T, dX, dU)
    cfg = TrajectoryStepConfig(min_step_mult=0.2, max_step_mult=3.0)
    prev, new = (old_dyn, old_cost), (new_dyn, new_cost)
    known = {"previous": None}
    plain = adapt_step_mult(cfg, 0.7, prev, new, before, after, known=known)
    assert plain == adapt_step_mult(cfg, 0.7, prev, new, before, after)
    assert known["measured"] == expected_cost(after, *new)
    # What the caller knows is used in place of E[before | prev]: the exact value gives the same
    # multiplier, another value another one.
    assert adapt_step_mult(cfg, 0.7, prev, new, before, after, known={"previous": expected_cost(before, *prev)}) == plain
    other = expected_cost(before, *prev) + 10.0 * abs(expected_cost(before, *prev) - expected_cost(after, *prev))
    want = StepAdaptation(mult_min=0.2, mult_max=3.0).update(0.7, other, expected_cost(after, *prev),
                                                             expected_cost(after, *new))
    assert adapt_step_mult(cfg, 0.7, prev, new, before, after, known={"previous": other}) == want != plain
    # Nothing is measured without an adaptation.
    skipped = {"previous": None}
    adapt_step_mult(cfg, 0.7, (None, None), new, None, after, known=skipped)
    assert "measured" not in skipped


def test_step_adaptation_keeps_the_multiplier_when_a_models_cost_overflows(caplog):
    """A fitted model whose closed loop explodes (here A = 1e40 I) gives an infinite expected
    cost: the multiplier is kept and the skip is logged, instead of an error or a NaN step."""
    rng = np.random.default_rng(5)
    T, dX, dU = 12, 3, 2
    old_dyn, old_cost, before = random_problem(rng, T, dX, dU)
    blown = LinearGaussianDynamics(np.concatenate([np.tile(1e40 * np.eye(dX), (T - 1, 1, 1)),
                                                   np.zeros((T - 1, dX, dU))], axis=2),
                                   np.zeros((T - 1, dX)), np.tile(np.eye(dX), (T - 1, 1, 1)),
                                   np.zeros(dX), np.eye(dX))
    with np.errstate(over="ignore", invalid="ignore"):
        assert not np.isfinite(expected_cost(before, blown, old_cost))
    cfg = TrajectoryStepConfig()
    with caplog.at_level("WARNING", logger="gpskit.trajopt.step"):
        assert adapt_step_mult(cfg, 0.7, (old_dyn, old_cost), (blown, old_cost), before, before) == 0.7
        assert adapt_step_mult(cfg, 0.7, (blown, old_cost), (old_dyn, old_cost), before, before) == 0.7
    assert sum("step adaptation skipped" in r.getMessage() for r in caplog.records) == 2


# ---------------------------------------------------------------------- config.json and options

def test_step_settings_are_written_flat_into_each_algorithms_section():
    cfg = RunConfig(gps=GPSConfig(step=TrajectoryStepConfig(kl_step=0.3), policy=PolicyFitConfig(epochs=7)),
                    mdgps=MDGPSConfig(dynamics=DynamicsConfig(prior="none")))
    d = to_dict(cfg)
    assert d["gps"]["kl_step"] == 0.3 and d["gps"]["epochs"] == 7 and "step" not in d["gps"]
    assert d["mdgps"]["prior"] == "none" and d["mdgps"]["max_step_mult"] == 2.0
    assert d["mdgps"]["exploration_decay"] == to_dict(GPSConfig())["exploration_decay"] == 1.0
    assert d["lqr_flm"] == {**to_dict(TrajectoryStepConfig(min_step_mult=0.3, solved_share=0.6, solved_max_step_mult=0.15,
                                                           solved_below_floor=True)),
                            **to_dict(DynamicsConfig()), "fallback": True,
                            "fallback_tolerance": 0.1, "fallback_shrink": 0.2,
                            "fallback_keeps_solved_noise": True, "fallback_noise": 2.0, "line_search": ""}
    assert d["lqr_flm"]["solved_shrink"] == 0.3 and d["lqr_flm"]["solved_max_shrinks"] == 10
    assert from_dict(RunConfig, d) == cfg
    # A partial section keeps the section's own defaults (MDGPS's max_step_mult is 2).
    md = from_dict(MDGPSConfig, {"kl_step": 0.5})
    assert md.step == replace(MDGPSConfig().step, kl_step=0.5) and md.step.max_step_mult == 2.0
    with pytest.raises(ValueError, match="unknown field.*step"):
        from_dict(GPSConfig, {"step": {"kl_step": 0.5}})


def test_a_config_json_without_the_newer_fields_loads():
    """tests/data/old_config.json: config.json as gpskit wrote it before GPS and MDGPS had
    action_limits; it loads with the defaults for what it lacks."""
    data = json.loads((DATA / "old_config.json").read_text())
    assert "action_limits" not in data["gps"]
    cfg = from_dict(RunConfig, data)
    assert cfg.algo == "gps" and cfg.gps.step == GPSConfig().step and cfg.gps.step.exploration_decay == 1.0
    assert cfg.mdgps.step == MDGPSConfig().step and cfg.mdgps.step.max_step_mult == 2.0
    assert data["lqr_flm"]["min_step_mult"] == 0.01     # the default of then, written out
    stored_floor = replace(LQRFLMConfig(), step=replace(LQRFLMConfig().step, min_step_mult=0.01))
    assert cfg.lqr_flm == stored_floor and cfg.gps.dynamics == DynamicsConfig()
    for section in ("lqr_flm", "gps", "mdgps"):
        assert {k: v for k, v in to_dict(cfg)[section].items() if k in data[section]} == data[section]


def test_a_run_directory_from_before_the_stable_step_keeps_its_settings():
    """An LQR-FLM config.json without exploration_decay / fallback was trained without them:
    loaded as a run it gets the values that reproduce it, a new run the new defaults."""
    from gpskit.experiment.config import with_earlier_settings

    data = json.loads((DATA / "old_config.json").read_text())
    assert "exploration_decay" not in data["lqr_flm"] and "fallback" not in data["lqr_flm"]
    old = from_dict(RunConfig, with_earlier_settings(data))
    assert old.lqr_flm.step.exploration_decay == 1.0 and old.lqr_flm.fallback is False
    assert old.lqr_flm.fallback_noise == 0.0 and LQRFLMConfig().fallback_noise == 2.0
    new = from_dict(RunConfig, {})
    assert new.lqr_flm.step.exploration_decay == 0.97 and new.lqr_flm.fallback is True
    # The Gauss-Newton Hessian is LQR-FLM's default; runs written before it had the exact one.
    assert old.lqr_flm.step.cost_hessian == "exact" and new.lqr_flm.step.cost_hessian == "gauss-newton"
    assert new.gps.step.cost_hessian == new.mdgps.step.cost_hessian == "exact"
    # What a config.json says is kept.
    data["lqr_flm"].update(exploration_decay=0.5, fallback=True)
    kept = from_dict(RunConfig, with_earlier_settings(data))
    assert kept.lqr_flm.step.exploration_decay == 0.5 and kept.lqr_flm.fallback is True


def test_the_solved_bound_goes_below_the_floor_only_when_told():
    """solved_step_mult: from a batch with at least solved_share in, the multiplier is at most
    solved_max_step_mult, floored at min_step_mult unless solved_below_floor; a smaller share or
    a task without a success test keeps the adapted multiplier."""
    floored = TrajectoryStepConfig(min_step_mult=0.3, solved_share=0.6, solved_max_step_mult=0.15)
    below = replace(floored, solved_below_floor=True)
    assert floored.solved_step_mult(2.0, 0.6) == 0.3 and below.solved_step_mult(2.0, 0.6) == 0.15
    assert below.solved_step_mult(2.0, 1.0) == 0.15 and below.solved_step_mult(0.1, 1.0) == 0.1
    assert below.solved_step_mult(2.0, 0.4) == 2.0 and below.solved_step_mult(2.0, None) == 2.0
    # LQR-FLM's default steps by 0.15 from a mostly-in batch; GPS and MDGPS keep the floor.
    lqr = LQRFLMConfig().step
    assert lqr.solved_below_floor and lqr.solved_step_mult(lqr.min_step_mult, 0.6) == 0.15
    assert not GPSConfig().step.solved_below_floor and not MDGPSConfig().step.solved_below_floor


def test_a_run_directory_from_before_the_solved_rule_keeps_its_settings():
    """Without solved_shrink the rule was off; with it but without the bounds it was unbounded;
    the removed solved_distance loads at the one value the pegs' success test reproduces."""
    from gpskit.experiment.config import with_earlier_settings

    data = json.loads((DATA / "old_config.json").read_text())
    old = from_dict(RunConfig, with_earlier_settings(data)).lqr_flm
    assert old.step.solved_share == 1.0 and LQRFLMConfig().step.solved_share == 0.6
    assert not old.step.solved_below_floor
    assert not old.fallback_keeps_solved_noise and LQRFLMConfig().fallback_keeps_solved_noise
    # A config.json from before solved_below_floor keeps its bound at the floor at least: one
    # written with the bound 1 steps at 1, and one with a bound below the floor steps at the floor.
    before = dict(data, lqr_flm={**data["lqr_flm"], "solved_max_step_mult": 1.0, "solved_share": 0.6,
                                 "min_step_mult": 0.3})
    kept = from_dict(RunConfig, with_earlier_settings(before)).lqr_flm.step
    assert kept.solved_step_mult(5.0, 0.6) == 1.0 and LQRFLMConfig().step.solved_step_mult(5.0, 0.6) == 0.15
    before["lqr_flm"]["solved_max_step_mult"] = 0.15
    floored = from_dict(RunConfig, with_earlier_settings(before)).lqr_flm.step
    assert not floored.solved_below_floor and floored.solved_step_mult(5.0, 0.6) == 0.3
    assert old.step.solved_shrink == 1.0 and LQRFLMConfig().step.solved_shrink == 0.3
    # MDGPS (whose default has the step bound but no shrink) and GPS (neither) had no rule.
    old_md = from_dict(RunConfig, with_earlier_settings(data)).mdgps.step
    assert old_md.solved_max_step_mult >= old_md.max_step_mult and MDGPSConfig().step.solved_max_step_mult == 1.0
    for step in (old_md, GPSConfig().step, MDGPSConfig().step):
        assert step.solved_shrink == 1.0
    assert GPSConfig().step.solved_max_step_mult >= GPSConfig().step.max_step_mult
    # A wider maximum does not make the rule bind: an old GPS config with max_step_mult 20 loads
    # with the rule off, and a floor above the bound is the bound.
    data["gps"].update(max_step_mult=20.0, min_step_mult=12.0)
    wide = from_dict(RunConfig, with_earlier_settings(data)).gps.step
    assert wide.solved_step_mult(19.0, 1.0) == 19.0 and wide.solved_shrink == 1.0
    floor = replace(MDGPSConfig().step, min_step_mult=1.5)
    assert floor.solved_step_mult(1.8, 1.0) == 1.5 and floor.solved_step_mult(1.8, 0.8) == 1.8
    data.update(algo="lqr-flm", task="peg2d")
    data["lqr_flm"].update(solved_shrink=0.3, solved_distance=0.1)
    morning = from_dict(RunConfig, with_earlier_settings(data)).lqr_flm
    assert morning.step.solved_shrink == 0.3 and morning.step.solved_max_shrinks >= 80 \
        and morning.step.solved_max_step_mult >= 10
    data["lqr_flm"]["solved_distance"] = 0.2
    with pytest.raises(ValueError, match=r"solved_distance = 0.2: a setting this version no longer has"):
        with_earlier_settings(data)
    # It decided nothing with the rule off, or on a basket task; on a task now never solved it did.
    for task, shrink, ok in (("peg2d", 1.0, True), ("basket-in", 0.3, True), ("pointmass", 0.3, False)):
        data.update(task=task)
        data["lqr_flm"].update(solved_shrink=shrink, solved_distance=0.1)
        if ok:
            assert "solved_distance" not in with_earlier_settings(data)["lqr_flm"]
        else:
            with pytest.raises(ValueError, match="solved_distance"):
                with_earlier_settings(data)


@pytest.mark.parametrize("argv, check", [
    (["--kl-step", "0.3", "--max-step-mult", "4", "--action-limits", "--prior", "none"],
     lambda c: c.lqr_flm.step == replace(LQRFLMConfig().step, kl_step=0.3, max_step_mult=4.0, action_limits=True)
     and c.lqr_flm.dynamics.prior == "none"),
    (["--algo", "gps", "--gps.kl-step", "0.1", "--gps.prior-strength", "2", "--gps.epochs", "3"],
     lambda c: c.gps.step.kl_step == 0.1 and c.gps.dynamics.prior_strength == 2.0 and c.gps.policy.epochs == 3),
    (["--algo", "mdgps", "--mdgps.kl-step", "0.4", "--no-mdgps.adaptive-step", "--mdgps.regularization", "1e-4"],
     lambda c: c.mdgps.step == replace(MDGPSConfig().step, kl_step=0.4, adaptive_step=False)
     and c.mdgps.dynamics.regularization == 1e-4),
    # The chosen algorithm's options also go without the prefix; one named like a run option
    # (GPS's init_var, the policy's, against the run's --init-var) keeps it.
    (["--algo", "gps", "--kl-step", "0.1", "--no-adaptive-step", "--epochs", "3", "--gps.init-var", "0.5",
      "--init-var", "2"],
     lambda c: c.gps.step.kl_step == 0.1 and not c.gps.step.adaptive_step and c.gps.policy.epochs == 3
     and c.gps.policy.init_var == 0.5 and c.init_var == 2.0 and c.lqr_flm.step.kl_step == 0.2)])
def test_the_options_keep_their_spellings(argv, check):
    argv = ["train", "peg2d", *argv]
    cfg = _build_config(_parser(argv).parse_args(argv))
    assert check(cfg)


@pytest.mark.parametrize("argv, message", [
    (["peg2d", "--gps.kl-step", "0.1"], "--gps.kl-step: an option of --algo gps, and this run's algorithm is "
                                        "lqr-flm (peg2d's recommendation); give --algo gps"),
    (["hole2d", "--algo", "lqr-flm", "--lambda-step", "2"], "--lambda-step: an option of --algo gps, and this "
                                                            "run's algorithm is lqr-flm; give --algo gps"),
    (["peg2d", "--no-mdgps.adaptive-step"], "--no-mdgps.adaptive-step: an option of --algo mdgps")])
def test_another_algorithms_option_is_refused_naming_its_algorithm(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--quiet", "train", *argv, "--out", "/tmp/unused-gpskit"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_run_written_before_the_newer_fields_resumes(tmp_path):
    """A run whose config.json and checkpoint digest lack gps.action_limits (as runs written
    before it existed do) resumes exactly; an edit of a deciding setting is still refused."""
    small = ["--gps.epochs", "3", "--gps.hidden-units", "8", "--samples", "3", "--seed", "2"]
    ref, old = tmp_path / "ref", tmp_path / "old"
    assert main(["--quiet", "train", "pointmass", "--algo", "gps", "--iterations", "2", "--out", str(ref)] + small) == 0
    assert main(["--quiet", "train", "pointmass", "--algo", "gps", "--iterations", "1", "--out", str(old)] + small) == 0
    data = json.loads((old / "config.json").read_text())
    del data["gps"]["action_limits"]
    (old / "config.json").write_text(json.dumps(data))
    arrays, meta = load_npz(old / "checkpoint.npz")
    save_npz(old / "checkpoint.npz", arrays, meta={**meta, "config_sha256": config_digest(data)})
    assert main(["--quiet", "resume", str(old), "--iterations", "2"]) == 0
    strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("time_")} for r in rows]  # noqa: E731
    assert strip(read_csv(old / "metrics.csv")) == strip(read_csv(ref / "metrics.csv"))
    data["gps"]["kl_step"] = 0.5
    (old / "config.json").write_text(json.dumps(data))
    assert main(["--quiet", "resume", str(old), "--iterations", "3"]) == 2


def test_exploration_decay_scales_the_stepped_covariance_and_nothing_else():
    rng = np.random.default_rng(3)
    T, dX, dU = 10, 4, 2
    dyn, cost, prev = random_problem(rng, T, dX, dU)
    plain = trajectory_step(TrajectoryStepConfig(exploration_decay=1.0), dyn, cost, prev, 1.0, 1.0)
    decayed = trajectory_step(TrajectoryStepConfig(exploration_decay=0.8), dyn, cost, prev, 1.0, 1.0)
    np.testing.assert_array_equal(decayed.controller.K, plain.controller.K)
    np.testing.assert_array_equal(decayed.controller.k, plain.controller.k)
    np.testing.assert_allclose(decayed.controller.covar, 0.8 * plain.controller.covar, rtol=1e-15)
    assert (decayed.eta, decayed.kl) == (plain.eta, plain.kl)
    # Every later step starts from less noise: over iterations the covariance keeps falling.
    assert np.all(np.linalg.eigvalsh(decayed.controller.covar) < np.linalg.eigvalsh(plain.controller.covar))


def test_a_batch_is_judged_against_the_best_measured_controller():
    rng = np.random.default_rng(4)
    a, b, c = (random_controller(rng, 5, 3, 1) for _ in range(3))
    tol = 0.1
    keep, best = judge_batch(None, a, 100.0, 1.0, 2.0, resampled=False, tolerance=tol)
    assert keep and best.controller is a and (best.cost, best.count, best.first_cost) == (100.0, 1, 100.0)
    keep, best = judge_batch(best, b, 20.0, 3.0, 4.0, resampled=False, tolerance=tol)       # better: the new best
    assert keep and best.controller is b and (best.cost, best.first_cost, best.step_mult, best.eta) == (20.0, 100.0, 3.0, 4.0)
    # Worse by less than 10 % of the improvement so far (80): kept, and b stays the best.
    keep, same = judge_batch(best, c, 27.9, 1.0, 1.0, resampled=False, tolerance=tol)
    assert keep and same is best
    keep, same = judge_batch(best, c, 28.1, 1.0, 1.0, resampled=False, tolerance=tol)      # clearly worse: dropped
    assert not keep and same is best
    # The best drawn again: its batches are averaged, and a bad draw of it is not dropped.
    keep, again = judge_batch(best, b, 60.0, 1.0, 1.0, resampled=True, tolerance=tol)
    assert keep and again.controller is b and (again.cost, again.count) == (40.0, 2)
    keep, same = judge_batch(best, c, float("inf"), 1.0, 1.0, resampled=False, tolerance=tol)
    assert not keep and same is best
    # The success share: a new best keeps its batch's; the best's own batches join its mean; a
    # batch without a share (no success test) leaves it unknown.
    _, first = judge_batch(None, a, 100.0, 1.0, 1.0, resampled=False, tolerance=tol, share=1.0)
    assert first.share == 1.0
    _, better = judge_batch(first, b, 20.0, 1.0, 1.0, resampled=False, tolerance=tol, share=0.6)
    assert better.share == 0.6
    _, joined = judge_batch(better, b, 30.0, 1.0, 1.0, resampled=True, tolerance=tol, share=0.0)
    assert joined.share == pytest.approx(0.3) and joined.count == 2
    _, thrice = judge_batch(joined, b, 30.0, 1.0, 1.0, resampled=True, tolerance=tol, share=0.6)
    assert thrice.share == pytest.approx(0.4)
    assert judge_batch(joined, b, float("inf"), 1.0, 1.0, resampled=True, tolerance=tol, share=1.0)[1] is joined
    assert judge_batch(better, b, 30.0, 1.0, 1.0, resampled=True, tolerance=tol)[1].share is None
    assert judge_batch(None, a, 100.0, 1.0, 1.0, resampled=False, tolerance=tol)[1].share is None
    with pytest.raises(ValueError, match="^cost: "):
        judge_batch(None, c, float("nan"), 1.0, 1.0, resampled=False, tolerance=tol)
    assert isinstance(again, BestController)


def test_sampling_noise_alone_does_not_drop_a_step():
    """Before much has been gained (first − best small), the tolerance alone would drop any
    batch a little worse than the best; the noise term keeps batches within ``noise`` standard
    errors of the difference (from the best's own spread), and still drops clearly worse ones."""
    rng = np.random.default_rng(6)
    a, b, c = (random_controller(rng, 5, 3, 1) for _ in range(3))
    kw = dict(resampled=False, tolerance=0.1)
    _, best = judge_batch(None, a, 100.0, 1.0, 1.0, error=5.0, **kw)
    _, best = judge_batch(best, b, 99.0, 1.0, 1.0, error=4.0, **kw)             # the new best, error 4
    assert best.controller is b and best.error == 4.0
    assert not judge_batch(best, c, 105.0, 1.0, 1.0, error=30.0, **kw)[0]         # tolerance: 0.1
    keep, same = judge_batch(best, c, 105.0, 1.0, 1.0, error=30.0, noise=2.0, **kw)
    assert keep and same is best                                                  # within 2·√2·4 = 11.3
    assert not judge_batch(best, c, 111.0, 1.0, 1.0, error=0.1, noise=2.0, **kw)[0]
    # The best drawn again: the error of its mean over two batches.
    _, again = judge_batch(best, b, 97.0, 1.0, 1.0, resampled=True, tolerance=0.1, error=3.0, noise=2.0)
    assert (again.cost, again.count) == (98.0, 2) and again.error == pytest.approx(np.hypot(4.0, 3.0) / 2)


def _shifted(cost, offset):
    """The same cost plus a constant per time step: a model whose estimates all move by T·offset."""
    from gpskit.types import QuadraticCost
    return QuadraticCost(cost.Cm, cost.cv, cost.cc + offset)


def test_new_model_improvement_ignores_a_shift_of_the_new_models_estimates():
    """Two fits to two batches can disagree about the level of every controller's cost by more
    than a small step changes it. Measured across the two models, that level difference swamps
    the improvement and the multiplier falls to its clip; measured under the new model alone
    (both controllers), it cancels."""
    rng = np.random.default_rng(11)
    T, dX, dU = 10, 3, 2
    dyn, cost, before = random_problem(rng, T, dX, dU)
    after = kl_constrained_update(dyn, cost, before, 0.5).controller
    predicted = expected_cost(before, dyn, cost) - expected_cost(after, dyn, cost)
    assert predicted > 0
    paper = TrajectoryStepConfig(min_step_mult=1e-3)
    new = TrajectoryStepConfig(min_step_mult=1e-3, actual_improvement="new-model")
    # The same model again: both measures see the actual improvement equal to the predicted one.
    same = adapt_step_mult(paper, 1.0, (dyn, cost), (dyn, cost), before, after)
    assert adapt_step_mult(new, 1.0, (dyn, cost), (dyn, cost), before, after) == pytest.approx(same)
    assert same == pytest.approx(5.0)
    for offset in (-3.0, 0.7, 10.0):
        shifted = (dyn, _shifted(cost, offset * predicted / T))
        assert adapt_step_mult(new, 1.0, (dyn, cost), shifted, before, after) == pytest.approx(same)
    # Across the models a rise of the level by 10 improvements reads as a step that made things worse.
    assert adapt_step_mult(paper, 1.0, (dyn, cost), (dyn, _shifted(cost, 10.0 * predicted / T)),
                           before, after) == pytest.approx(0.1)


def _peg_like_problem():
    """The lq toy's double integrator with the peg tasks' cost on its position (l2 + log, alpha
    1e-5, x10 at the last step, action weight 1e-3) towards (0.15, 0), expanded around noisy
    rollouts of the toy's own LQR controller, which end near the origin: 0.05-0.3 from the
    target, where the log term's curvature is negative."""
    from lq_toy import LinearToy

    from gpskit.costs import ActionCost, StateTargetCost, time_ramp
    from gpskit.trajopt import lqr_backward

    toy = LinearToy(T=20)
    cost = ActionCost(np.full(2, 1e-3)) + StateTargetCost(
        [[0, 1]], [np.array([0.15, 0.0])], w_l2=10.0, w_log=1.0, alpha=1e-5,
        ramp=time_ramp("constant", toy.T, final_weight=10.0))
    rng = np.random.default_rng(0)
    ctrl = lqr_backward(toy.exact_dynamics(), toy.exact_cost())
    ctrl = replace(ctrl, covar=np.tile(0.01 * np.eye(2), (toy.T, 1, 1)))
    X = np.empty((5, toy.T, 4))
    U = np.empty((5, toy.T, 2))
    for i in range(5):
        x = toy.start + np.r_[0.1 * rng.normal(size=2), 0.0, 0.0]
        for t in range(toy.T):
            X[i, t] = x
            U[i, t] = ctrl.K[t] @ x + ctrl.k[t] + 0.1 * rng.normal(size=2)
            x = toy.A @ x + toy.B @ U[i, t]
    final = np.linalg.norm(X[:, -1, :2] - [0.15, 0.0], axis=1)
    assert np.all((0.05 < final) & (final < 0.3)), final
    return toy, cost, X, U, ctrl


def test_the_gauss_newton_step_has_a_solution_where_the_exact_hessian_has_none():
    """The exact expansion of the peg cost around rollouts 0.1-0.2 from the target is indefinite,
    so maximum-entropy LQR without the KL term (the widest step) has no solution; the
    Gauss-Newton expansion of the same cost (the same values and gradients at the samples,
    tests/test_costs.py) has one, and the KL-constrained step meets its bound with it."""
    from gpskit.trajopt import NotPositiveDefiniteError, lqr_backward

    toy, cost, X, U, ctrl = _peg_like_problem()
    exact = TrajectoryStepConfig(cost_hessian="exact").expand(cost, X, U)
    gn_step = TrajectoryStepConfig(cost_hessian="gauss-newton")
    gn = gn_step.expand(cost, X, U)
    assert np.linalg.eigvalsh(exact.Cm).min() < -1.0
    assert np.linalg.eigvalsh(gn.Cm).min() > -1e-9
    dyn = toy.exact_dynamics()
    with pytest.raises(NotPositiveDefiniteError):
        lqr_backward(dyn, exact)
    lqr_backward(dyn, gn)
    result = trajectory_step(gn_step, dyn, gn, ctrl, 1.0, 1.0)
    assert result.converged and abs(result.kl - result.kl_bound) <= 0.1 * result.kl_bound


def test_every_trajectory_step_expands_the_cost_with_the_chosen_hessian(tmp_path):
    """LQR-FLM, GPS and MDGPS all expand through TrajectoryStepConfig.expand: with
    --cost-hessian gauss-newton each asks the task's cost for its Gauss-Newton derivatives."""
    from gpskit.costs import StateTargetCost

    calls = []
    original = StateTargetCost.gauss_newton_derivatives

    def counted(self, X, U):
        calls.append(X.shape)
        return original(self, X, U)

    for algo, extra in (("lqr-flm", []), ("gps", ["--gps.epochs", "1"]), ("mdgps", ["--mdgps.epochs", "1"])):
        calls.clear()
        flag = "--cost-hessian" if algo == "lqr-flm" else f"--{algo}.cost-hessian"
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(StateTargetCost, "gauss_newton_derivatives", counted)
            argv = ["--quiet", "train", "pointmass", "--algo", algo, "--iterations", "1", "--samples", "2",
                    "--out", str(tmp_path / algo), flag, "gauss-newton", *extra]
            assert main(argv) == 0
        assert calls, algo
        cfg = json.loads((tmp_path / algo / "config.json").read_text())
        assert cfg[algo.replace("-", "_")]["cost_hessian"] == "gauss-newton"
