"""Hostile command-line input to ``jaxverify simulate``, ``certify`` and ``validate``: each case
ends as one clean line on stderr naming the flag and what was expected (exit code 2), or as a
correct outcome (exit code 0, nothing on stderr). Every network is the tiny 2-4-4-1 one of
:func:`tests.helpers.lqr_weights` (or a broken file beside it); no case reaches a solve.

:data:`ISSUE_INPUTS` lists, one by one, the failing inputs of issue 10's sections 1-6, each with
the test cases that now give its one-line error and exit code or its correct outcome: a case
of :data:`CASES` (``case:ID``) or a test elsewhere (``FILE::TEST``) where the input needs a
solved certificate, a results file or an interrupt.
"""

import ast
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxverify.network import network_from_weights, save_weights
from tests.helpers import lqr_weights, run_cli

ROOT = Path(__file__).resolve().parent.parent

EXIT_OK, EXIT_USAGE = 0, 2

SIM = ("simulate", "--weights", "{net}", "--steps", "5")
CERT = ("certify", "--weights", "{net}")
VAL = ("validate", "--certificate", "{tmp}/absent.json")  # size limits come before reading it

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
    # issue 11: bounds and region radii flags
    ("cert-crown-paper", [*CERT, "--profile", "paper", "--bounds", "crown"], EXIT_USAGE,
     "--bounds: expected ibp with --profile paper"),
    ("cert-radii-rounds-0", [*CERT, "--region-radii", "per-neuron", "--radii-rounds", "0"],
     EXIT_USAGE, "--radii-rounds: expected an integer in [1, 10], got 0"),
    ("cert-per-neuron-grid", [*CERT, "--region-radii", "per-neuron", "--grid", "eps1=0.1,0.2"],
     EXIT_USAGE, "--region-radii: per-neuron radii refine one point"),
    # the pendulum's IQC range: (0, pi], for the pendulum only
    ("cert-phi-0", [*CERT, "--phi", "0"], EXIT_USAGE, "--phi: expected a finite number in (0"),
    ("cert-phi-above-pi", [*CERT, "--phi", "3.2"], EXIT_USAGE,
     "--phi: expected a finite number in (0, 3.14159], got 3.2"),
    ("cert-phi-system-file", [*CERT, "--phi", "1", "--system", "{tmp}/absent.toml"], EXIT_USAGE,
     "--phi: expected --system pendulum with --phi"),
    # 3. --converge-tol: finite > 0
    ("sim-converge-tol-negative", [*SIM, "--converge-tol", "-1"], EXIT_USAGE,
     "--converge-tol: expected a finite number > 0, got -1"),
    ("sim-converge-tol-inf", [*SIM, "--converge-tol", "inf"], EXIT_USAGE,
     "--converge-tol: expected a finite number > 0"),
    # 4. sizes bounded, the limit in the message
    ("sim-steps-limit", [*SIM, "--steps", "100000000"], EXIT_USAGE,
     "--steps: expected an integer in [1, 10000000]"),
    ("sim-steps-1e9", [*SIM, "--steps", "1000000000"], EXIT_USAGE,
     "--steps: expected an integer in [1, 10000000], got 1000000000"),
    ("sim-steps-beyond-float", [*SIM, "--steps", "1" + "0" * 400], EXIT_USAGE,
     "--steps: expected an integer in [1, 10000000]"),
    ("sim-steps-memory", [*SIM, "--steps", "10000000", "--vartheta", "1,2,3",
                          "--x0", "0.1,0.1;0.2,0.2;0.3,0.3;0.4,0.4"], EXIT_USAGE,
     "--steps: expected a simulation whose trajectories fit in 2 GiB"),
    ("sim-s-max-limit", [*SIM, "--scheme", "stc", "--s-max", "100000"], EXIT_USAGE,
     "--s-max: expected an integer in [1, 1000]"),
    ("sim-s-max-1e8", [*SIM, "--scheme", "stc", "--s-max", "100000000"], EXIT_USAGE,
     "--s-max: expected an integer in [1, 1000], got 100000000"),
    ("val-grid-100000", [*VAL, "--grid", "100000"], EXIT_USAGE,
     "--grid: expected at most 2001 grid points per axis, got 100000"),
    ("val-samples-1e10", [*VAL, "--samples", "10000000000"], EXIT_USAGE,
     "--samples: expected at most 1e+13 trajectory-steps (--max-trajectory-steps), got "
     "10000000000 samples x 2000 steps = 2e+13"),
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
     "--weights: expected a network with n = 2 inputs (the loop's state), got W1 of shape "
     "(4, 3)"),
    ("sim-weights-2-outputs", ["simulate", "--weights", "{tmp}/out2", "--steps", "5"], EXIT_USAGE,
     "--weights: expected a network with m = 1 outputs (the loop's input), got W2 of shape "
     "(2, 4)"),
    ("cert-weights-3-inputs", ["certify", "--weights", "{tmp}/in3"], EXIT_USAGE,
     "--weights: expected a network R^2 -> R^1, got R^3 -> R^1"),
    ("sim-one-layer-is-fine", ["simulate", "--weights", "{tmp}/one_layer", "--steps", "5"],
     EXIT_OK, "vartheta=4"),  # a linear controller can be simulated (not certified)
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
     "--weights: expected a network with at least one hidden layer (the sector argument of "
     "Lemma 1 needs one), got the single layer W1 of shape (1, 2)"),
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
    # 11. the trigger's flags are named, with the scheme that uses them
    ("sim-eps1-2", [*SIM, "--eps1", "2"], EXIT_USAGE,
     "--eps1: expected a finite number in [0, 1] (epsilon_1 of (as2), (st2); used by --scheme "
     "etc and stc), got 2"),
    ("sim-stc-eps2-negative", [*SIM, "--scheme", "stc", "--eps2", "-0.1"], EXIT_USAGE,
     "--eps2: expected a finite number in [0, 1] (epsilon_2 of (as2), (st2); used by --scheme "
     "etc and stc), got -0.1"),
    ("sim-mu-1", [*SIM, "--mu", "1"], EXIT_USAGE,
     "--mu: expected a finite number in [0, 1) (mu of (as3); used by --scheme etc), got 1"),
    ("sim-alpha0-negative", [*SIM, "--alpha0", "-1"], EXIT_USAGE,
     "--alpha0: expected a finite number >= 0 (alpha(0) of (as3); used by --scheme etc), "
     "got -1"),
    ("sim-g-used-by-etc", [*SIM, "--g", "0.5"], EXIT_USAGE,
     "--g: expected g > 0 with 1 - mu - 1/g >= 0 (Remark 1; used by --scheme etc)"),
    ("sim-periodic-ignores-mu", [*SIM, "--scheme", "periodic", "--mu", "1"], EXIT_OK,
     "vartheta=4"),
    # 12. output paths, checked before any work
    ("sim-json-directory", [*SIM, "--json", "{tmp}"], EXIT_USAGE,
     "--json: expected a file path, got the directory"),
    ("sim-plot-proc", [*SIM, "--plot", "/proc/nonexistent/fig.png"], EXIT_USAGE,
     "--plot: expected a file path in a writable directory"),
    ("sim-plot-txt", [*SIM, "--plot", "{tmp}/fig.txt"], EXIT_USAGE,
     "--plot: expected a file ending in .png, .pdf, .svg"),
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
    # 13. the options of a cvxpy solver, checked by a trial solve of a 2 x 2 SDP
    ("cert-clarabel-opt-unknown-key", [*CERT, "--solver", "CLARABEL", "--solver-opt", "nosuch=1"],
     EXIT_USAGE, "--solver-opt: expected settings that the solver CLARABEL accepts, got "
                 "nosuch=1 (TypeError: Clarabel: unrecognized solver setting 'nosuch'.)"),
    ("cert-clarabel-opt-wrong-type",
     [*CERT, "--solver", "CLARABEL", "--solver-opt", "max_iter=1.5"], EXIT_USAGE,
     "--solver-opt: expected settings that the solver CLARABEL accepts, got max_iter=1.5"),
    ("cert-scs-opt-unknown-key", [*CERT, "--solver", "SCS", "--solver-opt", "nosuch=1"],
     EXIT_USAGE, "--solver-opt: expected settings that the solver SCS accepts, got nosuch=1"),
    ("cert-scs-opt-wrong-type", [*CERT, "--solver", "SCS", "--solver-opt", "eps_abs=1e-6",
                                 "--solver-opt", "max_iters=1.5"], EXIT_USAGE,
     "--solver-opt: expected settings that the solver SCS accepts, got max_iters=1.5"),
    ("cert-scs-opt-not-a-number", [*CERT, "--solver", "SCS", "--solver-opt", "eps_abs=abc"],
     EXIT_USAGE, "--solver-opt: expected settings that the solver SCS accepts, got "
                 "eps_abs='abc'"),
    ("cert-scs-opts-zero-tol-many-iters-are-quick",
     [*CERT, "--solver", "SCS", "--solver-opt", "eps_abs=0", "--solver-opt", "eps_rel=0",
      "--solver-opt", "max_iters=1000000000", "--weights", "{tmp}/absent"], EXIT_USAGE,
     "--weights: weights not found"),  # the options pass their trial at once
    ("cert-solver-not-sdp", [*CERT, "--solver", "OSQP"], EXIT_USAGE,
     "--solver: expected a solver of semidefinite programs, got 'OSQP'"),
    ("cert-fallback-not-sdp", [*CERT, "--fallback", "HIGHS"], EXIT_USAGE,
     "--fallback: expected a solver of semidefinite programs, got 'HIGHS'"),
    ("cert-g-0", [*CERT, "--g", "0"], EXIT_USAGE, "--g: expected g > 0 with 1 - mu - 1/g >= 0"),
    ("cert-mu-1", [*CERT, "--mu", "1"], EXIT_USAGE,
     "--mu: expected a finite number in [0, 1) (mu of (as3); used by --scheme etc), got 1"),
    ("cert-eps1-2", [*CERT, "--eps1", "2"], EXIT_USAGE,
     "--eps1: expected a finite number in [0, 1] (epsilon_1 of (as2), (st2); used by --scheme "
     "etc and stc), got 2"),
    ("cert-delta-rho-negative", [*CERT, "--delta-rho", "-1"], EXIT_USAGE,
     "--delta-rho: expected a finite number > 0"),
    ("cert-xi-ratio-nan", [*CERT, "--xi-ratio", "nan"], EXIT_USAGE,
     "--xi-ratio: expected a finite number > 0"),
    ("cert-missing-weights", ["certify", "--weights", "{tmp}/absent"], EXIT_USAGE,
     "--weights: weights not found"),
]


CHECK = "tests/certificates/test_check.py"
OUTPUTS = "tests/cli/test_outputs.py"
CLI_VALIDATE = "tests/cli/test_cli_validate.py"
CLI_SIMULATE = "tests/cli/test_cli_simulate.py"
VALIDATION = "tests/validation/test_validate.py"

ISSUE_INPUTS = [
    # (issue 10, section.item: the input as the issue states it, [the tests that cover it])
    # 1. A certificate file is believed as written
    ("1.a: variables.P x 0.85 with settings.delta_rho 0.1 -> 0.3 passed validate",
     [f"{CHECK}::test_validate_and_simulate_refuse_an_edited_certificate",
      f"{CHECK}::test_each_edit_is_named[P shrunk, region grown]"]),
    ("1.b: variables.Xi1 x 100 passed validate",
     [f"{CHECK}::test_validate_and_simulate_refuse_an_edited_certificate",
      f"{CHECK}::test_each_edit_is_named[Xi1 x 100]"]),
    ("1.c: an infeasible certificate with status flipped to verified and variables copied in",
     [f"{CHECK}::test_an_infeasible_certificate_with_status_flipped_and_variables_copied_in"]),
    ("1.d: sound: true with emptied unsound_reasons on a paper-profile certificate",
     [f"{CHECK}::test_validate_and_simulate_refuse_an_edited_certificate",
      f"{CHECK}::test_each_edit_is_named[paper certificate claims sound]"]),
    ("1.e: ellipsoid.P1 not compared with variables",
     [f"{CHECK}::test_each_edit_is_named[ellipsoid edited]"]),
    ("1.f: top-level P1 not compared with variables",
     [f"{CHECK}::test_each_edit_is_named[top-level P1 edited]"]),
    ("1.g: lmi_max_eig not compared with variables",
     [f"{CHECK}::test_each_edit_is_named[margin edited]"]),
    ("1.h: validating after the weight files changed ran on a different network",
     [f"{CHECK}::test_another_network_is_named", f"{CHECK}::test_jaxverify_check_command"]),
    ("1.i: --weights of other widths ran silently",
     [f"{CHECK}::test_another_network_is_named"]),
    # 2. Results files are destroyed
    ("2.a: an interrupted --grid replaced the earlier results",
     [f"{OUTPUTS}::test_interrupt_after_the_first_grid_point_keeps_its_row",
      f"{OUTPUTS}::test_grid_appends_to_an_existing_json_lines_file"]),
    ("2.b: a typo in --grid replaced the earlier results (44 KB -> 0 B)",
     ["case:cert-grid-typo",
      f"{OUTPUTS}::test_a_typo_in_a_sweep_leaves_the_json_lines_file_as_it_was"]),
    ("2.c: --search opened the JSON-lines file with 'w' before the first point",
     [f"{OUTPUTS}::test_interrupt_after_the_first_search_point_keeps_the_earlier_rows",
      f"{OUTPUTS}::test_a_typo_in_a_sweep_leaves_the_json_lines_file_as_it_was"]),
    ("2.d: two processes writing the same file left 0 valid lines",
     [f"{OUTPUTS}::test_grid_refuses_a_json_lines_file_locked_by_another_writer"]),
    # 3. Output paths are checked after the work
    ("3.a: --json to a directory: a traceback after the solve",
     ["case:sim-json-directory", f"{OUTPUTS}::test_json_path_refused_before_any_solve"]),
    ("3.b: --json to an unwritable place: a traceback after the solve",
     [f"{OUTPUTS}::test_json_path_refused_before_any_solve"]),
    ("3.c: --plot to /proc/...", ["case:sim-plot-proc"]),
    ("3.d: --plot to a .txt name",
     ["case:sim-plot-txt", f"{OUTPUTS}::test_plot_suffix_refused"]),
    ("3.e: Ctrl-C ended in a KeyboardInterrupt traceback",
     [f"{OUTPUTS}::test_interrupted_single_runs_exit_130_in_one_line",
      f"{CLI_SIMULATE}::test_sigint_stops_a_long_simulation_between_segments"]),
    ("3.f: an interrupted validate kept nothing",
     [f"{CLI_VALIDATE}::test_validate_cli_interrupted_writes_the_completed_chunks",
      f"{CLI_VALIDATE}::test_validate_cli_interrupted_in_a_later_phase"]),
    # 4. Sizes are unbounded
    ("4.a: validate --samples 1000000000 built all initial states first (7 GB after 19 s)",
     [f"{VALIDATION}::test_sample_rows_of_a_huge_set_need_memory_of_the_rows_only",
      f"{VALIDATION}::test_monte_carlo_of_many_samples_keeps_no_per_run_arrays",
      "case:val-samples-1e10", f"{CLI_VALIDATE}::test_validate_cli_refuses_oversize_runs"]),
    ("4.b: simulate --steps 1000000000 grew past 6 GB", ["case:sim-steps-1e9"]),
    ("4.c: simulate --s-max 100000000 grew past 6 GB", ["case:sim-s-max-1e8"]),
    ("4.d: --grid 100000 ended in a 74.5 GiB allocation traceback",
     ["case:val-grid-100000", f"{CLI_VALIDATE}::test_validate_cli_refuses_oversize_runs"]),
    ("4.e: simulate --steps 100000000 printed nothing for a minute and ignored SIGINT",
     ["case:sim-steps-limit",
      f"{CLI_SIMULATE}::test_a_long_simulation_shows_a_progress_line",
      f"{CLI_SIMULATE}::test_a_ctrl_c_between_segments_keeps_the_completed_steps",
      f"{CLI_SIMULATE}::test_sigint_stops_a_long_simulation_between_segments"]),
    # 5. Silently accepted values, and messages that blame the wrong thing
    ("5.a: simulate --g 0 ran although 1 - mu - 1/g < 0", ["case:sim-g-0", "case:sim-g-remark1"]),
    ("5.b: simulate --umax nan meant no saturation", ["case:sim-umax-nan"]),
    ("5.c: certify --umax nan meant no saturation", ["case:cert-umax-nan"]),
    ("5.d: --converge-tol -1 was accepted", ["case:sim-converge-tol-negative"]),
    ("5.e: runs not converged within a short --steps were reported as diverged",
     ["case:sim-short-steps-not-converged",
      f"{CLI_VALIDATE}::test_validate_cli_short_steps_are_not_converged"]),
    ("5.f: a 1-layer network made certify crash with IndexError",
     ["case:cert-no-hidden-layer"]),
    ("5.g: W1 with 3 inputs blamed --x0", ["case:sim-weights-3-inputs",
                                           "case:cert-weights-3-inputs"]),
    ("5.h: --eps-margin -1 was reported as --solver", ["case:cert-eps-margin-negative"]),
    ("5.i: a text file named .npz was called 'pickled (object) data'",
     ["case:sim-npz-is-text", "case:cert-npz-is-text"]),
    ("5.j: an empty W2.csv gave a numpy warning and a meaningless expected shape",
     ["case:sim-empty-w2", "case:cert-empty-w2"]),
    # 6. Exit codes
    ("6.a: certify exited 0 when no certificate was found",
     [f"{OUTPUTS}::test_certify_without_a_verified_certificate_exits_1"]),
    ("6.b: validate exited 0 on FAILED", [f"{OUTPUTS}::test_validate_failed_exits_1"]),
]
"""Issue 10 says 33 inputs; its sections 1-6 name the 36 above (it counted some together)."""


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


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    return {node.name for node in ast.walk(tree) if isinstance(node, ast.FunctionDef)}


def test_every_input_of_the_issue_maps_to_a_test():
    """Each input of the issue's sections 1-6 names at least one test, and each named test
    exists: a case id of CASES, or a test function (and its parameter id) in its file."""
    assert len(ISSUE_INPUTS) == 36 and len({i for i, _ in ISSUE_INPUTS}) == 36
    ids = {c[0] for c in CASES}
    for label, refs in ISSUE_INPUTS:
        assert refs, label
        for ref in refs:
            if ref.startswith("case:"):
                assert ref[5:] in ids, (label, ref)
                continue
            file, _, test = ref.partition("::")
            name, _, param = test.partition("[")
            path = ROOT / file
            assert path.is_file() and name in _test_names(path), (label, ref)
            if param:
                assert f'"{param[:-1]}"' in path.read_text(), (label, ref)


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
