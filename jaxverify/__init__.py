"""jaxverify: verify neural-network feedback controllers with aperiodic sampling, in JAX.

The public API is re-exported here; see README.md for the command line.
"""

from jaxverify.activations import ACTIVATIONS, Activation, get_activation, saturation
from jaxverify.bounds import Interval, NetworkSectors, ibp, local_sector, network_sectors
from jaxverify.certificates import (
    Certificate, Ellipsoid, RoASearch, SolverOptions, Status, certify_event_triggered,
    certify_time_triggered, largest_certified_roa,
)
from jaxverify.errors import (
    CertificateFormatError, JaxVerifyError, SettingError, ShapeError, SolverError,
    UnsoundSettingError, WeightsError,
)
from jaxverify.network import (
    MLP, Network, find_pendulum_weights, forward, load_weights, network_from_flax,
    network_from_weights, network_to_flax, preactivations, save_weights,
)
from jaxverify.plots import plot_roa
from jaxverify.simulate import Summary, Trajectory, rollout, rollout_batch
from jaxverify.systems import (
    IQCFilter, Loop, Plant, augment, combine_iqcs, off_by_one_iqc, pendulum, pendulum_plant,
    pendulum_sector, pendulum_slope, sector_iqc, step,
)
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger, with_vartheta

__all__ = [
    "ACTIVATIONS", "Activation", "get_activation", "saturation",
    "Interval", "NetworkSectors", "ibp", "local_sector", "network_sectors",
    "Certificate", "Ellipsoid", "RoASearch", "SolverOptions", "Status",
    "certify_event_triggered", "certify_time_triggered", "largest_certified_roa",
    "CertificateFormatError", "JaxVerifyError", "SettingError", "ShapeError", "SolverError",
    "UnsoundSettingError", "WeightsError",
    "MLP", "Network", "find_pendulum_weights", "forward", "load_weights", "network_from_flax",
    "network_from_weights", "network_to_flax", "preactivations", "save_weights",
    "plot_roa", "Summary", "Trajectory", "rollout", "rollout_batch",
    "IQCFilter", "Loop", "Plant", "augment", "combine_iqcs", "off_by_one_iqc", "pendulum",
    "pendulum_plant", "pendulum_sector", "pendulum_slope", "sector_iqc", "step",
    "DynamicEventTrigger", "Periodic", "SelfTrigger", "with_vartheta",
]
