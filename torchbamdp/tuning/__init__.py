"""Gradient-based tuning: roll-out policies tuned through the belief MDP, noise levels fitted from logs.

* :class:`Objective` / :class:`ObjectiveConfig` - the differentiable expected discounted return of a policy
  (``"belief"``: through G; ``"closed_loop"``: true system and filter in the loop).
* :func:`tune` -> :class:`TuningResult` - Adam / SGD / L-BFGS on common random numbers, validation on fixed
  draws, progress bar, ``/tuning`` MCAP log (:func:`read_tuning`).
* :func:`beliefs_from_logs` - the beliefs of earlier runs as start beliefs.
* :func:`fit_noise` -> :class:`NoiseFit` - maximum likelihood of noise levels through the EKF's innovations.
* :func:`make_policy`, :func:`save_policy`, :func:`load_policy` - tunable policies by name and ``gains.json``.
"""

from .data import LoggedTrajectories, beliefs_from_logs, trajectories_from_logs
from .log import TUNING_TOPIC, TuningWriter, read_tuning
from .noise import NOISE_FIELDS, NoiseFit, fit_noise, innovation_log_likelihood
from .objective import MODES, Objective, ObjectiveConfig
from .policies import POLICIES, load_policy, make_policy, save_policy
from .tune import OPTIMIZERS, TuningInterrupted, TuningResult, tune

__all__ = ["Objective", "ObjectiveConfig", "MODES", "tune", "TuningResult", "TuningInterrupted", "TuningWriter", "OPTIMIZERS", "beliefs_from_logs",
           "trajectories_from_logs", "LoggedTrajectories", "fit_noise", "NoiseFit", "NOISE_FIELDS",
           "innovation_log_likelihood", "make_policy", "save_policy", "load_policy", "POLICIES", "read_tuning",
           "TUNING_TOPIC"]
