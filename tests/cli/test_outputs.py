"""How the commands write their results (jaxverify.cli._output): output paths checked before any
work, atomic JSON, JSON lines appended under a lock, Ctrl-C kept as exit 130, and the exit code
1 of a negative verdict."""

import fcntl
import functools
import json

import jax
import pytest

from jaxverify.certificates import CERTIFY
from jaxverify.cli import EXIT_USAGE
from jaxverify.cli._common import EXIT_INTERRUPTED, EXIT_NEGATIVE, CLIError
from jaxverify.cli._output import JsonLinesSink, check_output_path, write_json_atomic
from jaxverify.network import network_from_weights, save_weights
from tests.cli.test_cli_validate import _stable_certificate
from tests.helpers import lqr_weights, run_cli

# The small LQR-like network with its output layer negated: u = +K x near 0 destabilises the
# pendulum, so the periodic certificate SDP is infeasible (the IPM says so in ~0.1 s).
CERTIFY_FLIPPED = ("--scheme", "periodic", "--with-sector", "--fallback", "none")


@pytest.fixture
def flipped_weights(tmp_path):
    weights = lqr_weights()
    with jax.enable_x64(True):
        save_weights(network_from_weights(weights[:-1] + [-weights[-1]]), tmp_path / "flipped")
    return str(tmp_path / "flipped")


@pytest.fixture
def no_solve(monkeypatch):
    """The periodic certify function fails the test if it is called."""
    real = CERTIFY["periodic"]

    @functools.wraps(real)
    def refuse(*args, **kwargs):
        raise AssertionError("certify was called although the output path was refused")

    monkeypatch.setitem(CERTIFY, "periodic", refuse)


def _one_line(err: str, flag: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("grid", [(), ("--grid", "delta_rho=0.2,0.3")])
@pytest.mark.parametrize("where", ["directory", "proc"])
def test_json_path_refused_before_any_solve(tmp_path, capsys, flipped_weights, no_solve, grid,
                                            where):
    path = str(tmp_path) if where == "directory" else "/proc/nonexistent/x.json"
    code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                           *grid, "--json", path)
    assert code == EXIT_USAGE
    line = _one_line(err, "--json")
    assert ("directory" if where == "directory" else "not writable") in line
    assert ("JSON-lines" in line) == bool(grid)


@pytest.mark.parametrize("command, argv", [
    ("simulate", ()), ("certify", ()), ("validate", ("--certificate", "absent.json"))])
def test_plot_suffix_refused(tmp_path, capsys, no_solve, command, argv):
    plot = tmp_path / "figure.txt"
    code, _, err = run_cli(capsys, command, *argv, "--plot", str(plot))
    assert code == EXIT_USAGE
    assert ".png, .pdf, .svg" in _one_line(err, "--plot")
    assert list(tmp_path.iterdir()) == []


def test_check_output_path_creates_parents_and_leaves_nothing_when_refusing(tmp_path):
    assert check_output_path("--json", tmp_path / "a" / "b" / "x.json") == tmp_path / "a/b/x.json"
    assert (tmp_path / "a" / "b").is_dir()
    assert check_output_path("--json", None) is None
    (tmp_path / "file").write_text("")
    with pytest.raises(CLIError, match="--json: .*file is not a directory"):
        check_output_path("--json", tmp_path / "file" / "c" / "x.json")
    with pytest.raises(CLIError, match="--plot: expected a file ending in .png, .pdf, .svg"):
        check_output_path("--plot", tmp_path / "new" / "x.jpg", (".png", ".pdf", ".svg"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "file"]


def test_write_json_atomic_replaces_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "r.json"
    path.write_text("old")
    write_json_atomic(path, {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})  # not serialisable: the old file stays
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_json_lines_sink_appends_and_ends_a_cut_line(tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text('{"row": 1}\n{"row": 2, "cut')
    with JsonLinesSink(path) as sink:
        sink.write({"row": 3})
    assert path.read_text().splitlines() == ['{"row": 1}', '{"row": 2, "cut', '{"row": 3}']
    assert sink.written == 1


def test_grid_appends_to_an_existing_json_lines_file(tmp_path, capsys, flipped_weights):
    js = tmp_path / "grid.jsonl"
    earlier = [{"kind": "point", "point": {"delta_rho": 9.0}}, {"kind": "search"}]
    js.write_text("".join(json.dumps(r) + "\n" for r in earlier))
    code, out, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                             "--grid", "delta_rho=0.2,0.3", "--json", str(js))
    assert code == EXIT_NEGATIVE, err  # no point verified
    rows = [json.loads(line) for line in js.read_text().splitlines()]
    assert rows[:2] == earlier
    assert [r["point"] for r in rows[2:]] == [{"delta_rho": 0.2}, {"delta_rho": 0.3}]
    assert all(r["certificate"]["verified"] is False for r in rows[2:])
    assert f"wrote {js}" in out


def test_grid_refuses_a_json_lines_file_locked_by_another_writer(tmp_path, capsys,
                                                                 flipped_weights, no_solve):
    js = tmp_path / "grid.jsonl"
    js.write_text('{"row": 1}\n')
    with js.open("a") as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                               "--grid", "delta_rho=0.2,0.3", "--json", str(js))
    assert code == EXIT_USAGE
    assert "being written by another process" in _one_line(err, "--json")
    assert js.read_text() == '{"row": 1}\n'


def test_interrupt_after_the_first_grid_point_keeps_its_row(tmp_path, capsys, monkeypatch,
                                                            flipped_weights):
    real = CERTIFY["periodic"]
    calls = []

    @functools.wraps(real)
    def first_then_interrupt(*args, **kwargs):
        calls.append(kwargs["delta_rho"])
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setitem(CERTIFY, "periodic", first_then_interrupt)
    js = tmp_path / "grid.jsonl"
    code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                           "--grid", "delta_rho=0.2,0.3,0.4", "--json", str(js))
    assert code == EXIT_INTERRUPTED and calls == [0.2, 0.3]
    assert _one_line(err, "interrupted") == f"interrupted: kept 1 completed points in {js}"
    rows = [json.loads(line) for line in js.read_text().splitlines()]
    assert [r["point"] for r in rows] == [{"delta_rho": 0.2}]


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("command", ["simulate", "certify", "validate"])
def test_interrupted_single_runs_exit_130_in_one_line(tmp_path, capsys, monkeypatch,
                                                      flipped_weights, command):
    import jaxverify.simulate
    import jaxverify.validation

    monkeypatch.setattr(jaxverify.simulate, "rollout_batch", _interrupt)
    monkeypatch.setattr(jaxverify.validation, "validate_certificate", _interrupt)
    monkeypatch.setitem(CERTIFY, "periodic", functools.wraps(CERTIFY["periodic"])(_interrupt))
    argv = {"simulate": ("--weights", flipped_weights, "--steps", "10"),
            "certify": (*CERTIFY_FLIPPED, "--weights", flipped_weights),
            "validate": ("--certificate", str(_stable_certificate(tmp_path)), "--trust-certificate")}[command]
    js = tmp_path / "out.json"
    code, _, err = run_cli(capsys, command, *argv, "--json", str(js))
    assert code == EXIT_INTERRUPTED
    assert _one_line(err, "interrupted") == f"interrupted: {command} stopped before it finished"
    assert not js.exists()


def test_certify_without_a_verified_certificate_exits_1(tmp_path, capsys, flipped_weights):
    js = tmp_path / "c.json"
    code, out, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                             "--json", str(js))
    assert code == EXIT_NEGATIVE, err
    doc = json.loads(js.read_text())
    assert doc["verified"] is False and doc["status"] != "verified"
    assert [p.name for p in tmp_path.iterdir() if p.is_file()] == ["c.json"]
    assert f"wrote {js}" in out


def test_validate_failed_exits_1(tmp_path, capsys, x64):
    cert = _stable_certificate(tmp_path, flipped=True)
    code, out, _ = run_cli(capsys, "validate", "--certificate", str(cert), "--trust-certificate", "--samples", "100",
                           "--steps", "200", "--grid", "0", "--chunk-size", "100")
    assert code == EXIT_NEGATIVE
    assert any(line.startswith("FAILED: ") for line in out.splitlines())
