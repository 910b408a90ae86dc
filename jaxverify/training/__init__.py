"""Training: an expert (MPC, LQR), imitation with optax, and certified training that uses the
certificate's optimal value, differentiated through the SDP's duals, in its loss (DESIGN.md,
"one JAX definition of each LMI"); the trigger's co-design by an outer sweep.

Stages: :mod:`~jaxverify.training.expert` -> :mod:`~jaxverify.training.imitation` ->
:mod:`~jaxverify.training.certified` (gradients from :mod:`~jaxverify.training.sensitivity`) ->
:mod:`~jaxverify.training.codesign` (a fresh certificate, transmissions, the Pareto front).
"""

from jaxverify.training.certified import (
    CertificateSettings, CertifiedSettings, TrainState, certified_training, initial_state,
    mse_budget, network_of, score, trained_settings,
)
from jaxverify.training.codesign import (
    ParetoPoint, certify, pareto_front, pareto_sweep, search_delta_rho, transmissions,
)
from jaxverify.training.dataset import Dataset, load_dataset, sample_box, save_dataset
from jaxverify.training.expert import (
    MPC, LQRExpert, MPCSettings, MPCSolution, build_mpc, linearise, lqr_dataset, lqr_gain,
    lqr_saturated, mpc_dataset,
)
from jaxverify.training.imitation import (
    ImitationResult, ImitationSettings, imitate, imitation_mse,
)
from jaxverify.training.sensitivity import (
    Sensitivity, gradient_function, lagrangian_term, phase1, sensitivity,
)

__all__ = [
    "CertificateSettings", "CertifiedSettings", "TrainState", "certified_training",
    "initial_state", "mse_budget", "network_of", "score", "trained_settings",
    "ParetoPoint", "certify", "pareto_front", "pareto_sweep", "search_delta_rho",
    "transmissions",
    "Dataset", "load_dataset", "sample_box", "save_dataset",
    "MPC", "LQRExpert", "MPCSettings", "MPCSolution", "build_mpc", "linearise", "lqr_dataset",
    "lqr_gain", "lqr_saturated", "mpc_dataset",
    "ImitationResult", "ImitationSettings", "imitate", "imitation_mse",
    "Sensitivity", "gradient_function", "lagrangian_term", "phase1", "sensitivity",
]
