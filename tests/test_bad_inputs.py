"""Hostile command-line input to ``jaxverify simulate`` and ``jaxverify certify``: each case ends
as one clean line on stderr naming the flag and what was expected (exit code 2), or as a
correct outcome (exit code 0, nothing on stderr). Every network is the tiny 2-4-4-1 one of
:func:`tests.helpers.lqr_weights` (or a broken file beside it); no case reaches a solve."""

import jax
import numpy as np
import pytest

from jaxverify.network import network_from_weights, save_weights
from tests.helpers import lqr_weights, run_cli

EXIT_OK, EXIT_USAGE = 0, 2

SIM = ("simulate", "--weights", "{net}", "--steps", "5")
CERT = ("certify", "--weights", "{net}")

CASES = [
    # 1. g = 0, and g with 1 - mu - 1/g < 0 (README: exit 2)
    ("sim-g-0", [*SIM, "--g", "0"], EXIT_USAGE, "--g: expected g > 0 with 1 - mu - 1/g >= 0"),
    ("sim-g-remark1", [*SIM, "--mu", "0.5", "--g", "1.5"], EXIT_USAGE,
     "--g: expected g > 0 with 1 - mu - 1/g >= 0"),
    ("sim-g-nan", [*SIM, "--g", "nan"], EXIT_USAGE, "--g: expected g > 0"),
    # 2. --umax: finite > 0, or 0 for none
    ("sim-umax-nan", [*SIM, "--umax", "nan"], EXIT_USAGE, "--umax: expected a finite number > 0"),
    ("sim-umax-inf", [*SIM, "--umax", "inf"], EXIT_USAGE, "--umax: expected a finite number > 0"),
    ("sim-umax-negative", [*SIM, "--umax", "-1"], EXIT_USAGE, "or 0 for none, got -1"),
    ("sim-umax-0-is-none", [*SIM, "--umax", "0"], EXIT_OK, "converged"),
    ("cert-umax-nan", [*CERT, "--umax", "nan"], EXIT_USAGE, "--umax: expected a finite number > 0"),
    # 3. --converge-tol: finite > 0
    ("sim-converge-tol-negative", [*SIM, "--converge-tol", "-1"], EXIT_USAGE,
     "--converge-tol: expected a finite number > 0, got -1"),
    ("sim-converge-tol-inf", [*SIM, "--converge-tol", "inf"], EXIT_USAGE,
     "--converge-tol: expected a finite number > 0"),
    # 4. sizes bounded, the limit in the message
    ("sim-steps-limit", [*SIM, "--steps", "100000000"], EXIT_USAGE,
     "--steps: expected an integer in [1, 10000000]"),
    ("sim-steps-beyond-float", [*SIM, "--steps", "1" + "0" * 400], EXIT_USAGE,
     "--steps: expected an integer in [1, 10000000]"),
    ("sim-steps-memory", [*SIM, "--steps", "10000000", "--vartheta", "1,2,3",
                          "--x0", "0.1,0.1;0.2,0.2;0.3,0.3;0.4,0.4"], EXIT_USAGE,
     "--steps: expected a simulation whose trajectories fit in 2 GiB"),
    ("sim-s-max-limit", [*SIM, "--scheme", "stc", "--s-max", "100000"], EXIT_USAGE,
     "--s-max: expected an integer in [1, 1000]"),
    ("sim-vartheta-limit", [*SIM, "--vartheta", "100000"], EXIT_USAGE,
     "--vartheta: expected integers in [1, 1000]"),
    ("sim-vartheta-1e20", [*SIM, "--vartheta", "1e20"], EXIT_USAGE,
     "--vartheta: expected integers in [1, 1000]"),
    ("sim-vartheta-0", [*SIM, "--vartheta", "0"], EXIT_USAGE, "--vartheta: expected integers"),
    ("cert-s-max-limit", [*CERT, "--scheme", "stc", "--s-max", "100000"], EXIT_USAGE,
     "--s-max: expected an integer in [1, 1000]"),
    ("cert-vartheta-max-limit", [*CERT, "--vartheta-max", "100000"], EXIT_USAGE,
     "--vartheta-max: expected an integer in [1, 1000]"),
    ("cert-vartheta-min-0", [*CERT, "--vartheta-min", "0"], EXIT_USAGE,
     "--vartheta-min: expected an integer in [1, 1000]"),
    ("cert-vartheta-min-above-max", [*CERT, "--vartheta-min", "3", "--vartheta-max", "2"],
     EXIT_USAGE, "--vartheta-max: expected --vartheta-max >= --vartheta-min = 3, got 2"),
    ("cert-grid-vartheta-limit", [*CERT, "--grid", "vartheta_max=2,100000"], EXIT_USAGE,
     "--grid: expected vartheta_max values <= 1000"),
    # 5. a network of the wrong size blames --weights
    ("sim-weights-3-inputs", ["simulate", "--weights", "{tmp}/in3", "--steps", "5"], EXIT_USAGE,
     "--weights: expected a network with 2 inputs (the pendulum's state), got W1 of shape (4, 3)"),
    ("sim-weights-2-outputs", ["simulate", "--weights", "{tmp}/out2", "--steps", "5"], EXIT_USAGE,
     "--weights: expected a network with 1 output"),
    ("cert-weights-3-inputs", ["certify", "--weights", "{tmp}/in3"], EXIT_USAGE,
     "--weights: expected a network with 2 inputs (the pendulum's state), got W1 of shape (4, 3)"),
    # 6. solve margins name their own flag
    ("cert-eps-margin-negative", [*CERT, "--eps-margin", "-1"], EXIT_USAGE,
     "--eps-margin: expected a finite number >= 1e-09"),
    ("cert-eps-margin-nan", [*CERT, "--eps-margin", "nan"], EXIT_USAGE, "--eps-margin: expected"),
    ("cert-nonstrict-margin-negative", [*CERT, "--nonstrict-margin", "-1"], EXIT_USAGE,
     "--nonstrict-margin: expected a finite number >= 0"),
    # 7. broken weight files
    ("sim-npz-is-text", ["simulate", "--weights", "{tmp}/text.npz"], EXIT_USAGE,
     "--weights: expected a directory of W1.csv, W2.csv, ... or a .npz archive"),
    ("sim-npy-not-npz", ["simulate", "--weights", "{tmp}/array.npy"], EXIT_USAGE,
     "not a valid .npz archive"),
    ("sim-weights-csv-file-of-nan", ["simulate", "--weights", "{tmp}/nan.csv"], EXIT_USAGE,
     "not a valid .npz archive"),
    ("sim-empty-w2", ["simulate", "--weights", "{tmp}/empty_w2"], EXIT_USAGE,
     "W2.csv is empty: expected a matrix of comma-separated numbers"),
    ("sim-blank-w2", ["simulate", "--weights", "{tmp}/blank_w2"], EXIT_USAGE, "W2.csv is empty"),
    ("sim-w1-is-a-directory", ["simulate", "--weights", "{tmp}/dir_w1"], EXIT_USAGE,
     "--weights: cannot read"),
    ("sim-nan-weights", ["simulate", "--weights", "{tmp}/nan_dir"], EXIT_USAGE,
     "W1.csv contains NaN or inf values"),
    ("sim-missing-weights", ["simulate", "--weights", "{tmp}/absent"], EXIT_USAGE,
     "--weights: weights not found"),
    ("sim-empty-weights-path", ["simulate", "--weights", ""], EXIT_USAGE,
     "--weights: expected a directory of W1.csv"),
    ("cert-empty-w2", ["certify", "--weights", "{tmp}/empty_w2"], EXIT_USAGE, "W2.csv is empty"),
    ("cert-npz-is-text", ["certify", "--weights", "{tmp}/text.npz"], EXIT_USAGE,
     "not a valid .npz archive"),
    # 8. no hidden layer, and biases: certify refuses right after loading
    ("cert-no-hidden-layer", ["certify", "--weights", "{tmp}/one_layer"], EXIT_USAGE,
     "--weights: expected at least one hidden layer"),
    ("cert-biases", ["certify", "--weights", "{tmp}/biases"], EXIT_USAGE,
     "--weights: expected a bias-free network"),
    # 9. a finite run that has not converged within --steps is not "diverged"
    ("sim-short-steps-not-converged", [*SIM, "--steps", "3"], EXIT_OK, "False"),
    # 10. hostile input that already gave (or now gives) one clean line
    ("sim-x0-nan", [*SIM, "--x0", "nan,1"], EXIT_USAGE, "--x0: expected finite"),
    ("sim-x0-inf", [*SIM, "--x0", "inf,1"], EXIT_USAGE, "--x0: expected finite"),
    ("sim-x0-huge-no-warning", [*SIM, "--steps", "3", "--x0", "1e300,1e300"], EXIT_OK, "False"),
    ("sim-xi1-non-symmetric", [*SIM, "--xi1", "1,2;3,4"], EXIT_USAGE,
     "--xi1: expected a symmetric matrix"),
    ("sim-eps1-2", [*SIM, "--eps1", "2"], EXIT_USAGE, "--etc settings: expected eps1 in [0, 1]"),
    ("sim-mu-1", [*SIM, "--mu", "1"], EXIT_USAGE, "--etc settings: expected mu in [0, 1)"),
    ("sim-alpha0-negative", [*SIM, "--alpha0", "-1"], EXIT_USAGE,
     "--etc settings: expected alpha0 >= 0"),
    ("cert-grid-typo", [*CERT, "--grid", "delta_rh=0.1"], EXIT_USAGE,
     "--grid: expected NAME=V1,V2 with NAME in"),
    ("cert-search-reversed", [*CERT, "--search-delta-rho", "0.5,0.1"], EXIT_USAGE,
     "--search-delta-rho: expected LO,HI with 0 < LO < HI"),
    ("cert-search-tol-negative", [*CERT, "--search-delta-rho", "0.1,0.5", "--search-tol", "-1"],
     EXIT_USAGE, "--search-tol: expected a finite number > 0"),
    ("cert-solver-unknown", [*CERT, "--solver", "NOSUCH"], EXIT_USAGE,
     "--solver: expected a solver in IPM"),
    ("cert-fallback-unknown", [*CERT, "--fallback", "NOSUCH"], EXIT_USAGE,
     "--fallback: expected a solver in IPM"),
    ("cert-solver-opt-garbage", [*CERT, "--solver-opt", "garbage"], EXIT_USAGE,
     "--solver-opt: expected KEY=VALUE"),
    ("cert-solver-opt-not-a-number", [*CERT, "--solver-opt", "tol_feas=abc"], EXIT_USAGE,
     "--solver-opt: expected tol_feas a finite number >= 0"),
    ("cert-solver-opt-unknown-key", [*CERT, "--solver-opt", "nosuch=1"], EXIT_USAGE,
     "--solver-opt: expected an IPM option in"),
    ("cert-clarabel-opt-unknown-key", [*CERT, "--solver", "CLARABEL", "--solver-opt", "nosuch=1"],
     EXIT_USAGE, "--solver-opt: expected a Clarabel setting"),
    ("cert-clarabel-opt-wrong-type",
     [*CERT, "--solver", "CLARABEL", "--solver-opt", "max_iter=1.5"], EXIT_USAGE,
     "--solver-opt: expected a valid value of the Clarabel setting max_iter"),
    ("cert-g-0", [*CERT, "--g", "0"], EXIT_USAGE, "--g: expected g > 0 with 1 - mu - 1/g >= 0"),
    ("cert-mu-1", [*CERT, "--mu", "1"], EXIT_USAGE, "--mu: expected a finite number in [0, 1)"),
    ("cert-eps1-2", [*CERT, "--eps1", "2"], EXIT_USAGE, "--eps1: expected a finite number in [0, 1]"),
    ("cert-delta-rho-negative", [*CERT, "--delta-rho", "-1"], EXIT_USAGE,
     "--delta-rho: expected a finite number > 0"),
    ("cert-xi-ratio-nan", [*CERT, "--xi-ratio", "nan"], EXIT_USAGE,
     "--xi-ratio: expected a finite number > 0"),
    ("cert-missing-weights", ["certify", "--weights", "{tmp}/absent"], EXIT_USAGE,
     "--weights: weights not found"),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The tiny network and broken weight files, written once: ``{net}`` and ``{tmp}``."""
    tmp = tmp_path_factory.mktemp("bad_inputs")
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        weights = lqr_weights()
        save_weights(network_from_weights(weights), tmp / "net")
        save_weights(network_from_weights([rng.normal(size=(4, 3)), rng.normal(size=(1, 4))]),
                     tmp / "in3")
        save_weights(network_from_weights([rng.normal(size=(4, 2)), rng.normal(size=(2, 4))]),
                     tmp / "out2")
        save_weights(network_from_weights([rng.normal(size=(1, 2))]), tmp / "one_layer")
        save_weights(network_from_weights(weights, [np.ones(4), np.ones(4), np.ones(1)]),
                     tmp / "biases")
    (tmp / "text.npz").write_text("W1 = 1, 2\n")
    np.save(tmp / "array.npy", np.ones((4, 2)))
    np.savetxt(tmp / "nan.csv", np.full((4, 2), np.nan), delimiter=",")
    for name, w2 in (("empty_w2", ""), ("blank_w2", "\n  \n")):
        (tmp / name).mkdir()
        (tmp / name / "W1.csv").write_text((tmp / "net" / "W1.csv").read_text())
        (tmp / name / "W2.csv").write_text(w2)
    (tmp / "dir_w1" / "W1.csv").mkdir(parents=True)
    (tmp / "dir_w1" / "W2.csv").write_text("1,2\n")
    (tmp / "nan_dir").mkdir()
    np.savetxt(tmp / "nan_dir" / "W1.csv", np.full((4, 2), np.nan), delimiter=",")
    np.savetxt(tmp / "nan_dir" / "W2.csv", np.ones((1, 4)), delimiter=",")
    return {"net": str(tmp / "net"), "tmp": str(tmp)}


def test_case_table_is_large_and_ids_unique():
    assert len(CASES) >= 33
    assert len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("argv, expected_exit, fragment",
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(argv, expected_exit, fragment, files, capsys):
    command, *rest = (a.format(**files) for a in argv)
    code, out, err = run_cli(capsys, command, *rest)
    assert code == expected_exit, (out, err)
    assert "Traceback" not in out + err
    if expected_exit == EXIT_USAGE:
        lines = err.splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f"jaxverify {command}: error: --"), err
        assert fragment in lines[0], err
        assert out == ""
    else:
        assert err == "", err  # no warning either
        assert fragment in out, out
        assert "diverged" not in out
