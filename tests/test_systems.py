import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify.errors import SettingError, ShapeError
from jaxverify.systems import (
    IQCFilter, Plant, augment, combine_iqcs, off_by_one_iqc, pendulum, pendulum_plant,
    pendulum_sector, pendulum_slope, sector_iqc, step,
)

EXACT = 1e-14


def random_plant(rng, n=3, m=2, v=2, w=2):
    return Plant(
        A_Gamma=jnp.asarray(rng.normal(size=(n, n))), B_Gamma=jnp.asarray(rng.normal(size=(n, m))),
        F_Gamma=jnp.asarray(rng.normal(size=(n, w))), C_Gamma=jnp.asarray(rng.normal(size=(v, n))),
        D_Gamma=jnp.asarray(rng.normal(size=(v, m))), G_Gamma=jnp.zeros((v, w)),
    )


def random_filter(rng, psi=2, v=2, w=2, kappa=3):
    A = rng.normal(size=(psi, psi))
    A *= 0.9 / max(np.abs(np.linalg.eigvals(A)))
    M = rng.normal(size=(kappa, kappa))
    return IQCFilter(
        A_Phi=jnp.asarray(A), B_Phi=jnp.asarray(rng.normal(size=(psi, v))),
        F_Phi=jnp.asarray(rng.normal(size=(psi, w))), C_Phi=jnp.asarray(rng.normal(size=(kappa, psi))),
        D_Phi=jnp.asarray(rng.normal(size=(kappa, v))), G_Phi=jnp.asarray(rng.normal(size=(kappa, w))),
        M_Theta=jnp.asarray(M + M.T),
    )


@pytest.mark.parametrize("seed", range(5))
def test_augment_matches_plant_and_filter_step_by_step(seed, x64):
    """(aug) reproduces (sys) + (fil) for arbitrary u, omega."""
    rng = np.random.default_rng(seed)
    plant, filt = random_plant(rng), random_filter(rng)
    loop = augment(plant, filt)
    x, xi = rng.normal(size=3), rng.normal(size=2)
    u, omega = rng.normal(size=2), rng.normal(size=2)
    x_next = plant.A_Gamma @ x + plant.B_Gamma @ u + plant.F_Gamma @ omega
    nu = plant.C_Gamma @ x + plant.D_Gamma @ u + plant.G_Gamma @ omega
    xi_next = filt.A_Phi @ xi + filt.B_Phi @ nu + filt.F_Phi @ omega
    r = filt.C_Phi @ xi + filt.D_Phi @ nu + filt.G_Phi @ omega
    eta, ubar = np.concatenate([x, xi]), np.concatenate([u, omega])
    np.testing.assert_allclose(loop.A @ eta + loop.B @ ubar, np.concatenate([x_next, xi_next]), atol=EXACT * 100)
    np.testing.assert_allclose(loop.C @ eta + loop.D @ ubar, r, atol=EXACT * 100)


def test_pendulum_matrices_section5(x64):
    loop = pendulum()
    Ts, g, l, mu, m = 0.01, 9.8, 0.5, 0.05, 0.15
    A = np.asarray(loop.plant.A_Gamma)
    np.testing.assert_allclose(A, [[1, Ts], [Ts * g / l, 1 - Ts * mu / (m * l * l)]], atol=EXACT)
    np.testing.assert_allclose(np.asarray(loop.plant.B_Gamma).ravel(), [0, Ts / (m * l * l)], atol=EXACT)
    np.testing.assert_allclose(np.asarray(loop.plant.F_Gamma).ravel(), [0, -Ts * g / l], atol=EXACT)
    assert loop.z == 3 and loop.plant.nu_bound == 0.73


def test_pendulum_profiles_use_slope_or_sector(x64):
    phi = 0.73
    assert pendulum_sector(phi) == (0.0, pytest.approx((phi - np.sin(phi)) / phi))
    assert pendulum_slope(phi) == (0.0, pytest.approx(1 - np.cos(phi)))
    sound, paper = pendulum(profile="sound"), pendulum(profile="paper")
    assert float(sound.iqc.D_Phi[0, 0]) == pytest.approx(1 - np.cos(phi))
    assert float(paper.iqc.D_Phi[0, 0]) == pytest.approx((phi - np.sin(phi)) / phi)
    with pytest.raises(SettingError, match="profile"):
        pendulum(profile="fast")


def test_pendulum_step_uses_true_nonlinearity(x64):
    loop = pendulum()
    eta = jnp.asarray([0.3, -0.2, 0.0])
    nxt, omega = step(loop, eta, jnp.asarray([0.1]))
    x1, x2 = 0.3, -0.2
    expected_x2 = 0.196 * x1 + (1 - 0.01 * 0.05 / 0.0375) * x2 + 0.01 / 0.0375 * 0.1 - 0.196 * (x1 - np.sin(x1))
    assert float(omega[0]) == pytest.approx(x1 - np.sin(x1), abs=EXACT)
    assert float(nxt[1]) == pytest.approx(expected_x2, abs=1e-13)
    assert float(nxt[0]) == pytest.approx(x1 + 0.01 * x2, abs=EXACT)


def test_sector_iqc_holds_on_sector_bounded_samples(x64):
    rng = np.random.default_rng(0)
    lo, hi = pendulum_sector(0.73)
    filt = sector_iqc(lo, hi)
    nu = rng.uniform(-0.73, 0.73, size=1000)
    omega = nu - np.sin(nu)
    r = nu[:, None] * np.asarray(filt.D_Phi).T + omega[:, None] * np.asarray(filt.G_Phi).T
    values = np.einsum("ki,ij,kj->k", r, np.asarray(filt.M_Theta), r)
    assert values.min() >= -1e-15


def test_off_by_one_iqc_partial_sums_nonnegative_with_slope(x64):
    """Lemma 8's IQC holds for x - sin x with its slope bound, from xi(0) = 0 (rho = 1)."""
    rng = np.random.default_rng(1)
    filt = off_by_one_iqc(*reversed(pendulum_slope(0.73)))
    for _ in range(50):
        nu = rng.uniform(-0.73, 0.73, size=40)
        omega = nu - np.sin(nu)
        xi, total = 0.0, 0.0
        for k in range(len(nu)):
            r = np.asarray(filt.C_Phi).ravel() * xi + np.asarray(filt.D_Phi).ravel() * nu[k] + np.asarray(filt.G_Phi).ravel() * omega[k]
            total += r @ np.asarray(filt.M_Theta) @ r
            assert total >= -1e-12
            xi = float(filt.A_Phi[0, 0]) * xi + float(filt.B_Phi[0, 0]) * nu[k] + float(filt.F_Phi[0, 0]) * omega[k]


def test_combine_iqcs_blocks(x64):
    filt = combine_iqcs(off_by_one_iqc(0.25), sector_iqc(0.0, 0.08))
    assert filt.blocks == (2, 2) and filt.psi == 1 and filt.kappa == 4
    assert filt.names == ("off_by_one", "sector")
    loop = augment(pendulum_plant(), filt)
    assert loop.C.shape == (4, 3) and loop.D.shape == (4, 2)


def test_non_schur_filter_rejected():
    with pytest.raises(SettingError, match="Schur"):
        IQCFilter(
            A_Phi=jnp.eye(1) * 1.5, B_Phi=jnp.ones((1, 1)), F_Phi=jnp.ones((1, 1)),
            C_Phi=jnp.ones((2, 1)), D_Phi=jnp.ones((2, 1)), G_Phi=jnp.ones((2, 1)),
            M_Theta=jnp.eye(2),
        )


def test_shape_errors_name_the_matrix():
    with pytest.raises(ShapeError, match=r"expected B_Gamma of shape \(2, 1\), got \(3, 1\)"):
        Plant(
            A_Gamma=jnp.eye(2), B_Gamma=jnp.ones((3, 1)), F_Gamma=jnp.ones((2, 1)),
            C_Gamma=jnp.ones((1, 2)), D_Gamma=jnp.zeros((1, 1)), G_Gamma=jnp.zeros((1, 1)),
        )
    with pytest.raises(SettingError, match="algebraic loop"):
        Plant(
            A_Gamma=jnp.eye(2), B_Gamma=jnp.ones((2, 1)), F_Gamma=jnp.ones((2, 1)),
            C_Gamma=jnp.ones((1, 2)), D_Gamma=jnp.zeros((1, 1)), G_Gamma=jnp.ones((1, 1)),
        )
    with pytest.raises(ShapeError, match="expected an IQC filter"):
        augment(pendulum_plant(), sector_iqc(0, 1, v=2))


def test_loop_is_a_pytree_usable_under_jit_and_vmap(x64):
    loop = pendulum()
    etas = jnp.asarray(np.random.default_rng(2).normal(size=(7, 3)))
    batched = jax.jit(jax.vmap(lambda e: step(loop, e, jnp.zeros(1))[0]))(etas)
    single = np.stack([np.asarray(step(loop, e, jnp.zeros(1))[0]) for e in etas])
    np.testing.assert_allclose(batched, single, atol=EXACT)
    leaves, treedef = jax.tree_util.tree_flatten(loop)
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    np.testing.assert_array_equal(rebuilt.A, loop.A)
