"""Neural-network policies: a Gaussian MLP policy, supervised fitting and linearisation."""

from gpskit.policies.fit import FitResult, fit_policy, perturbed_states, teacher_targets, weighted_loss
from gpskit.policies.gaussian import ACTIVATIONS, POLICY_FORMAT, GaussianPolicy, PolicyError, PolicySpec, check_layout
from gpskit.policies.linearize import PolicyPrior, fit_policy_linearization, linearize_policy

__all__ = ["ACTIVATIONS", "POLICY_FORMAT", "GaussianPolicy", "PolicyError", "PolicySpec", "check_layout",
           "FitResult", "fit_policy", "perturbed_states", "teacher_targets", "weighted_loss", "PolicyPrior",
           "fit_policy_linearization", "linearize_policy"]
