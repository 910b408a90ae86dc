"""jaxverify: verify neural-network feedback controllers with aperiodic sampling, in JAX.

The public API is re-exported here and in the public subpackages (:mod:`jaxverify.sdp`,
:mod:`jaxverify.certificates`, :mod:`jaxverify.validation`); see README.md for the command line.
"""

from jaxverify.activations import ACTIVATIONS, Activation, get_activation, saturation
from jaxverify.bounds import Interval, NetworkSectors, ibp, local_sector, network_sectors
from jaxverify.certificates import (
    Certificate, CheckReport, Ellipsoid, Problem, RoASearch, certify_event_triggered,
    certify_self_triggered, check_certificate,
    certify_time_triggered, largest_certified_roa, solve_problem, trigger_from_certificate,
)
from jaxverify.errors import (
    CertificateFormatError, ExecutorError, ExecutorUnavailableError, JaxVerifyError,
    SettingError, ShapeError, SolverError, UnsoundSettingError, WeightsError,
)
from jaxverify.executor import LocalExecutor, RayExecutor, TaskFailure, make_executor
from jaxverify import network as _network
from jaxverify.network import (
    Network, find_pendulum_weights, forward, load_weights, network_from_flax,
    network_from_weights, network_sha256, network_to_flax, preactivations, save_weights,
)
from jaxverify.plots import plot_pareto, plot_roa, plot_simulation, plot_training, plot_validation
from jaxverify.sdp import SolverOptions, Status
from jaxverify.simulate import Summary, Trajectory, rollout, rollout_batch, rollout_many
from jaxverify.nonlinearities import (
    NONLINEARITIES, X_MINUS_SIN_X, Nonlinearity, nonlinearity_facts, x_minus_sin_x,
)
from jaxverify.system_file import (
    BUILTIN_SYSTEMS, SystemFile, SystemFunction, load_system, loop_from_record, parse_system,
)
from jaxverify.systems import (
    IQC_NAMES, IQCFilter, Loop, Plant, SystemRecord, augment, combine_iqcs, iqc_for,
    off_by_one_iqc, pendulum, pendulum_plant, pendulum_sector, pendulum_slope, sector_iqc, step,
)
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger, with_vartheta
from jaxverify.validation import (
    ValidationReport, empirical_roa, falsify, monte_carlo, sample_ellipsoid, validate_certificate,
)

__all__ = [
    "ACTIVATIONS", "Activation", "get_activation", "saturation",
    "Interval", "NetworkSectors", "ibp", "local_sector", "network_sectors",
    "Certificate", "CheckReport", "Ellipsoid", "Problem", "check_certificate", "RoASearch", "certify_event_triggered",
    "certify_self_triggered", "certify_time_triggered", "largest_certified_roa",
    "solve_problem", "trigger_from_certificate",
    "CertificateFormatError", "JaxVerifyError", "SettingError", "ShapeError", "SolverError",
    "UnsoundSettingError", "WeightsError", "ExecutorError", "ExecutorUnavailableError",
    "LocalExecutor", "RayExecutor", "TaskFailure", "make_executor",
    "MLP", "Network", "find_pendulum_weights", "forward", "load_weights", "network_from_flax",
    "network_from_weights", "network_sha256", "network_to_flax", "preactivations", "save_weights",
    "plot_pareto", "plot_roa", "plot_simulation", "plot_training", "plot_validation",
    "SolverOptions", "Status",
    "Summary", "Trajectory", "rollout", "rollout_batch", "rollout_many",
    "NONLINEARITIES", "X_MINUS_SIN_X", "Nonlinearity", "nonlinearity_facts", "x_minus_sin_x",
    "BUILTIN_SYSTEMS", "SystemFile", "SystemFunction", "load_system", "loop_from_record",
    "parse_system",
    "IQC_NAMES", "IQCFilter", "Loop", "Plant", "SystemRecord", "augment", "combine_iqcs",
    "iqc_for", "off_by_one_iqc", "pendulum", "pendulum_plant", "pendulum_sector",
    "pendulum_slope", "sector_iqc", "step",
    "DynamicEventTrigger", "Periodic", "SelfTrigger", "with_vartheta",
    "ValidationReport", "empirical_roa", "falsify", "monte_carlo", "sample_ellipsoid",
    "validate_certificate",
]


def __getattr__(name: str):
    """``jaxverify.MLP``: :data:`jaxverify.network.MLP`, whose flax is imported on first use."""
    if name == "MLP":
        return _network.MLP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
