"""Trajectory optimisation on linear-Gaussian models: LQR passes, KL terms, the eta dual and
the trajectory step of LQR-FLM, GPS and MDGPS."""

from gpskit.trajopt.dual import EtaSearchError, KLUpdate, kl_constrained_update, policy_constrained_update
from gpskit.trajopt.init import init_lqr, init_pd
from gpskit.trajopt.kl import kl_augmented_cost, trajectory_kl
from gpskit.trajopt.lqr import NotPositiveDefiniteError, cost_to_go, forward_pass, lqr_backward
from gpskit.trajopt.step import (BestController, StepAdaptation, TrajectoryStepConfig, adapt_step_mult,
                                 expected_cost, judge_batch, scaled_covariance, trajectory_step)

__all__ = ["EtaSearchError", "KLUpdate", "kl_constrained_update", "policy_constrained_update", "init_lqr",
           "init_pd", "kl_augmented_cost", "trajectory_kl", "NotPositiveDefiniteError", "cost_to_go",
           "forward_pass", "lqr_backward", "StepAdaptation", "TrajectoryStepConfig", "adapt_step_mult",
           "expected_cost", "trajectory_step", "BestController", "judge_batch", "scaled_covariance"]
