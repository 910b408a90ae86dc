"""The expert that the network imitates: a constrained MPC on the plant's linearisation (the
paper's Section 5 uses an explicit MPC from MPT3), or a saturated discrete LQR, and the data set
of state-action pairs it produces.

The MPC predicts with the linearisation of (sys) at the origin, ``x(k+1) = A x + B u`` with
``A = A_Gamma + F_Gamma J C_Gamma``, ``B = B_Gamma + F_Gamma J D_Gamma`` and ``J`` the Jacobian
of ``theta`` at ``nu = 0``. For the pendulum ``omega = x1 - sin x1`` has ``J = 0``, so the
prediction model is ``(A_Gamma, B_Gamma)`` (as in Yin et al. 2022, Section V). It solves

    min  sum_{k<N} x_k^T Q x_k + u_k^T R u_k + x_N^T P x_N
    s.t. x_0 = x(0),  x_{k+1} = A x_k + B u_k,  |u_k| <= u_max,  |nu_k| <= phi

with ``nu_k = C_Gamma x_k + D_Gamma u_k`` (``C_Gamma x_N`` at ``k = N``), i.e. ``|x1| <= phi``
for the pendulum, and ``P`` the solution of the discrete algebraic Riccati equation (DARE), so
that near the origin, where no constraint is active, the MPC is the LQR. It is one cvxpy problem
with the initial state a ``cp.Parameter`` (DPP): it is compiled once and re-solved per state.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from jaxverify.errors import SettingError, ShapeError
from jaxverify.systems import Loop, Plant
from jaxverify.training.dataset import Dataset, jsonable

TERMINAL_COSTS = ("dare", "stage")
PSD_TOL = 1e-12  # relative: Q's eigenvalues may dip this far below zero (rounding)
Progress = Callable[[int, int], None]


def _weight(value, size: int, name: str) -> np.ndarray:
    """A cost weight: a scalar ``c`` as ``c I`` or a ``size x size`` matrix; ``Q`` positive
    semidefinite, ``R`` positive definite."""
    arr = np.asarray(value, dtype=np.float64)
    arr = float(arr) * np.eye(size) if arr.ndim == 0 else arr
    if arr.shape != (size, size):
        raise ShapeError(f"expected {name} of shape {(size, size)} or a scalar, got {arr.shape}")
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T):
        raise SettingError(f"expected {name} finite and symmetric, got {arr.tolist()}")
    eig = np.linalg.eigvalsh(arr)
    if (name == "R" and eig.min() <= 0) or eig.min() < -PSD_TOL * max(1.0, np.abs(arr).max()):
        kind = "definite" if name == "R" else "semidefinite"
        raise SettingError(f"expected {name} positive {kind}, got eigenvalues {eig.tolist()}")
    return arr


def _sqrt_psd(M: np.ndarray) -> np.ndarray:
    """``L`` with ``L^T L = M`` for a symmetric positive semidefinite ``M``."""
    eig, V = np.linalg.eigh(M)
    return np.sqrt(np.clip(eig, 0.0, None))[:, None] * V.T


@dataclasses.dataclass(frozen=True)
class MPCSettings:
    """Settings of the MPC expert (defaults: the pendulum of Section 5).

    Attributes:
        horizon: prediction horizon N.
        Q: state weight, a scalar (times I) or an ``n x n`` matrix (nested tuples).
        R: input weight, a scalar (times I) or an ``m x m`` matrix.
        u_max: input bound ``|u_k| <= u_max`` (None: unconstrained).
        phi: bound ``|nu_k| <= phi`` (``|x1| <= phi``); None: the plant's ``nu_bound``.
        terminal_cost: ``"dare"`` (P from the DARE: the MPC is the LQR where no constraint is
            active) or ``"stage"`` (P = Q).
        solver: the cvxpy solver's name.
    """

    horizon: int = 10
    Q: float | tuple = 2.0
    R: float | tuple = 1.0
    u_max: float | None = 0.7
    phi: float | None = None
    terminal_cost: str = "dare"
    solver: str = "CLARABEL"

    def __post_init__(self):
        for name in ("Q", "R"):  # nested tuples: the settings stay hashable
            value = np.asarray(getattr(self, name), dtype=np.float64)
            object.__setattr__(self, name, float(value) if value.ndim == 0 else
                               tuple(map(tuple, np.atleast_2d(value).tolist())))
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise SettingError(f"expected an MPC horizon >= 1, got {self.horizon!r}")
        for name in ("u_max", "phi"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise SettingError(f"expected MPC {name} > 0 or None, got {value}")
        if self.terminal_cost not in TERMINAL_COSTS:
            raise SettingError(
                f"expected terminal_cost in {TERMINAL_COSTS}, got {self.terminal_cost!r}"
            )

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "Q": jsonable(self.Q), "R": jsonable(self.R)}


def _plant(loop_or_plant: Loop | Plant) -> Plant:
    return loop_or_plant.plant if isinstance(loop_or_plant, Loop) else loop_or_plant


def linearise(loop_or_plant: Loop | Plant) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the plant (sys) linearised at the origin, in float64.

    ``A = A_Gamma + F_Gamma J C_Gamma``, ``B = B_Gamma + F_Gamma J D_Gamma``, ``J = theta'(0)``.
    """
    plant = _plant(loop_or_plant)
    A, B, F, C, D = (np.asarray(getattr(plant, f"{k}_Gamma"), np.float64) for k in "ABFCD")
    with jax.enable_x64(True):
        J = np.asarray(jax.jacfwd(plant.theta)(jnp.zeros(plant.v, jnp.float64)), np.float64)
    J = J.reshape(plant.w, plant.v)
    return A + F @ J @ C, B + F @ J @ D


def lqr_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """The discrete LQR gain ``K`` (``u = -K x``) and the DARE solution ``P``."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


@dataclasses.dataclass(frozen=True, eq=False)
class MPCSolution:
    """One MPC solve.

    Attributes:
        status: cvxpy's status string (``"optimal"``, ``"infeasible"``, ...).
        ok: True if the solve is optimal; then ``u`` and ``x`` hold the prediction.
        u: predicted inputs, shape ``(N, m)``; ``u[0]`` is the expert's action.
        x: predicted states, shape ``(N + 1, n)``, ``x[0]`` the initial state.
        cost: the optimal cost (nan if not ok).
    """

    status: str
    ok: bool
    u: np.ndarray
    x: np.ndarray
    cost: float


@dataclasses.dataclass(frozen=True, eq=False)
class MPC:
    """The parametrised MPC problem, compiled once; :meth:`solve` per initial state.

    Build it with :func:`build_mpc`. Attributes: the settings, the prediction model ``(A, B)``,
    the weights ``Q, R, P``, the LQR gain ``K``, and the cvxpy objects.
    """

    settings: MPCSettings
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    K: np.ndarray
    phi: float | None
    problem: object
    x0: object
    x: object
    u: object

    def solve(self, x0) -> MPCSolution:
        """Solve from the initial state ``x0`` (shape ``(n,)``); never raises on a failure."""
        import cvxpy as cp

        n, m, N = self.A.shape[0], self.B.shape[1], self.settings.horizon
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (n,):
            raise ShapeError(f"expected an initial state of shape {(n,)}, got {x0.shape}")
        self.x0.value = x0
        try:
            with warnings.catch_warnings():  # "Solution may be inaccurate": the status says so
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=self.settings.solver)
            status = str(self.problem.status)
        except cp.error.SolverError as exc:
            status = f"solver_error: {exc}".splitlines()[0]
        ok = status == cp.OPTIMAL and self.u.value is not None
        if not ok:
            return MPCSolution(status, False, np.full((N, m), np.nan),
                               np.full((N + 1, n), np.nan), float("nan"))
        return MPCSolution(status, True, np.asarray(self.u.value).T.copy(),
                           np.asarray(self.x.value).T.copy(), float(self.problem.value))


def build_mpc(loop: Loop | Plant, settings: MPCSettings = MPCSettings()) -> MPC:
    """Build the MPC of the module docstring as one parametrised (DPP) cvxpy problem.

    Raises:
        ShapeError: Q or R has the wrong size.
        SettingError: the DARE has no stabilising solution, or the solver is not installed.
    """
    import cvxpy as cp

    if settings.solver not in cp.installed_solvers():
        raise SettingError(f"expected an installed cvxpy solver {cp.installed_solvers()}, got "
                           f"{settings.solver!r}")
    plant = _plant(loop)
    A, B = linearise(plant)
    n, m, N = plant.n, plant.m, settings.horizon
    Q, R = _weight(settings.Q, n, "Q"), _weight(settings.R, m, "R")
    try:
        K, P_dare = lqr_gain(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SettingError(f"expected a stabilisable (A, B) for the DARE, got: {exc}") from None
    P = (P_dare + P_dare.T) / 2 if settings.terminal_cost == "dare" else Q
    phi = settings.phi if settings.phi is not None else plant.nu_bound
    C, D = np.asarray(plant.C_Gamma, np.float64), np.asarray(plant.D_Gamma, np.float64)

    x0 = cp.Parameter(n, name="x0")
    x = cp.Variable((n, N + 1), name="x")
    u = cp.Variable((m, N), name="u")
    cost = (cp.sum_squares(_sqrt_psd(Q) @ x[:, :N]) + cp.sum_squares(_sqrt_psd(R) @ u)
            + cp.sum_squares(_sqrt_psd(P) @ x[:, N]))
    constraints = [x[:, 0] == x0, x[:, 1:] == A @ x[:, :N] + B @ u]
    if settings.u_max is not None:
        constraints.append(cp.abs(u) <= settings.u_max)
    if phi is not None:
        nu = C @ x[:, :N] + D @ u
        constraints += [cp.abs(nu) <= phi, cp.abs(C @ x[:, N]) <= phi]
    problem = cp.Problem(cp.Minimize(cost), constraints)
    return MPC(settings, A, B, Q, R, P, K, None if phi is None else float(phi), problem, x0, x, u)


def _as_states(states, n: int) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != n:
        raise ShapeError(f"expected states of shape (N, {n}), got {states.shape}")
    if not np.all(np.isfinite(states)):
        raise SettingError("expected finite states, got NaN or inf")
    return states


def _plant_summary(plant: Plant) -> dict:
    return {"n": plant.n, "m": plant.m, "nu_bound": plant.nu_bound,
            "A_Gamma": np.asarray(plant.A_Gamma, np.float64).tolist(),
            "B_Gamma": np.asarray(plant.B_Gamma, np.float64).tolist()}


def _finish(states, actions, ok, settings, what: str) -> Dataset:
    if not ok.any():
        raise SettingError(f"expected the {what} to be feasible at some state, got infeasible at "
                           f"all {len(states)} states; {settings['status_counts']}")
    bad = np.flatnonzero(~ok)
    return Dataset(states=states[ok], actions=actions[ok], infeasible=bad,
                   infeasible_states=states[bad], settings=settings)


def mpc_dataset(loop: Loop | Plant, settings: MPCSettings, states,
                progress: Progress | None = None) -> Dataset:
    """The MPC's first action ``u_0`` at each state (one compiled problem, re-solved).

    States where the MPC is infeasible or the solver fails (any status but ``"optimal"``,
    ``"optimal_inaccurate"`` included) are counted in ``Dataset.infeasible``, with cvxpy's
    status counts in ``Dataset.settings``, not dropped silently. The actions are clipped to ``[-u_max, u_max]`` (the solver meets the bound only
    up to its tolerance, ~1e-8).

    Args:
        progress: called as ``progress(done, total)`` about every 1% of the states.

    Raises:
        SettingError: the MPC is infeasible at every state.
    """
    plant = _plant(loop)
    states = _as_states(states, plant.n)
    mpc = build_mpc(plant, settings)
    total = len(states)
    actions = np.full((total, plant.m), np.nan)
    ok = np.zeros(total, dtype=bool)
    counts: dict[str, int] = {}
    every = max(1, total // 100)
    for i, x0 in enumerate(states):
        sol = mpc.solve(x0)
        counts[sol.status] = counts.get(sol.status, 0) + 1
        if sol.ok:
            actions[i], ok[i] = sol.u[0], True
        if progress is not None and ((i + 1) % every == 0 or i + 1 == total):
            progress(i + 1, total)
    if settings.u_max is not None:  # the solver meets |u| <= u_max up to its tolerance
        actions = np.clip(actions, -settings.u_max, settings.u_max)
    meta = {"expert": "mpc", "mpc": settings.to_dict(), "phi": mpc.phi,
            "plant": _plant_summary(plant), "status_counts": counts}
    return _finish(states, actions, ok, meta, "MPC")


@dataclasses.dataclass(frozen=True, eq=False)
class LQRExpert:
    """The saturated LQR ``u = clip(-K x, -u_max, u_max)``; callable on ``(..., n)`` states."""

    K: np.ndarray
    u_max: float | None
    Q: np.ndarray
    R: np.ndarray

    def __call__(self, x):
        u = jnp.asarray(x) @ jnp.asarray(-self.K.T, dtype=jnp.asarray(x).dtype)
        return u if self.u_max is None else jnp.clip(u, -self.u_max, self.u_max)

    def to_dict(self) -> dict:
        return {"expert": "lqr_saturated", "K": self.K.tolist(), "u_max": self.u_max,
                "Q": self.Q.tolist(), "R": self.R.tolist()}


def lqr_saturated(loop: Loop | Plant, Q=2.0, R=1.0, u_max: float | None = 0.7) -> LQRExpert:
    """The discrete LQR of the plant's linearisation, saturated at ``u_max``."""
    if u_max is not None and not u_max > 0:
        raise SettingError(f"expected u_max > 0 or None, got {u_max}")
    plant = _plant(loop)
    A, B = linearise(plant)
    Q, R = _weight(Q, plant.n, "Q"), _weight(R, plant.m, "R")
    K, _ = lqr_gain(A, B, Q, R)
    return LQRExpert(K=K, u_max=u_max, Q=Q, R=R)


def lqr_dataset(loop: Loop | Plant, expert: LQRExpert, states) -> Dataset:
    """The saturated LQR's actions at ``states`` (it is defined everywhere: none infeasible)."""
    plant = _plant(loop)
    states = _as_states(states, plant.n)
    with jax.enable_x64(True):
        actions = np.asarray(expert(jnp.asarray(states)), np.float64)
    meta = {**expert.to_dict(), "plant": _plant_summary(plant),
            "status_counts": {"optimal": len(states)}}
    return _finish(states, actions, np.ones(len(states), dtype=bool), meta, "LQR")


