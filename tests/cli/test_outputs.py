"""How the commands write their results (jaxverify.cli._output): output paths checked before any
work, atomic JSON, JSON lines appended under a lock, Ctrl-C kept as exit 130, and the exit code
1 of a negative verdict."""

import fcntl
import functools
import io
import json

import jax
import pytest

from jaxverify.certificates import CERTIFY
from jaxverify.cli import EXIT_USAGE
from jaxverify.cli._common import EXIT_INTERRUPTED, EXIT_NEGATIVE, CLIError
from jaxverify.cli._output import (
    JsonLinesSink,
    ProgressLine,
    check_output_path,
    write_json_atomic,
)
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


def _interrupt_the_second_certificate(monkeypatch) -> list:
    """The periodic certificate raises KeyboardInterrupt at its second call; returns the list
    of the delta_rho of every call."""
    real = CERTIFY["periodic"]
    calls = []

    @functools.wraps(real)
    def first_then_interrupt(*args, **kwargs):
        calls.append(kwargs["delta_rho"])
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setitem(CERTIFY, "periodic", first_then_interrupt)
    return calls


def test_interrupt_after_the_first_grid_point_keeps_its_row(tmp_path, capsys, monkeypatch,
                                                            flipped_weights):
    calls = _interrupt_the_second_certificate(monkeypatch)
    js = tmp_path / "grid.jsonl"
    code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                           "--grid", "delta_rho=0.2,0.3,0.4", "--json", str(js))
    assert code == EXIT_INTERRUPTED and calls == [0.2, 0.3]
    assert _one_line(err, "interrupted") == f"interrupted: kept 1 completed points in {js}"
    rows = [json.loads(line) for line in js.read_text().splitlines()]
    assert [r["point"] for r in rows] == [{"delta_rho": 0.2}]


def test_interrupt_after_the_first_search_point_keeps_the_earlier_rows(tmp_path, capsys,
                                                                      monkeypatch,
                                                                      flipped_weights):
    """--search-delta-rho appends as --grid does: a Ctrl-C at its second evaluation keeps the
    rows already in the file and the first evaluation's."""
    calls = _interrupt_the_second_certificate(monkeypatch)
    js = tmp_path / "search.jsonl"
    js.write_text('{"earlier": 1}\n')
    code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, "--weights", flipped_weights,
                           "--search-delta-rho", "0.2,0.4", "--json", str(js))
    assert code == EXIT_INTERRUPTED and len(calls) == 2
    assert _one_line(err, "interrupted") == f"interrupted: kept 1 completed points in {js}"
    rows = [json.loads(line) for line in js.read_text().splitlines()]
    assert rows[0] == {"earlier": 1} and len(rows) == 2
    assert rows[1]["point"] == {"delta_rho": calls[0]}


@pytest.mark.parametrize("argv, flag", [(("--grid", "delta_rh=0.1"), "--grid"),
                                        (("--search-delta-rho", "0.4,0.1"), "--search-delta-rho")])
def test_a_typo_in_a_sweep_leaves_the_json_lines_file_as_it_was(tmp_path, capsys, no_solve,
                                                                argv, flag):
    js = tmp_path / "rows.jsonl"
    js.write_text('{"row": 1}\n{"row": 2}\n')
    code, _, err = run_cli(capsys, "certify", *CERTIFY_FLIPPED, *argv, "--json", str(js))
    assert code == EXIT_USAGE
    _one_line(err, flag)
    assert js.read_text() == '{"row": 1}\n{"row": 2}\n'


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


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Stream(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def test_progress_line_on_a_terminal_waits_then_rewrites_in_place():
    clock, stream = _Clock(), _Stream(tty=True)
    line = ProgressLine("monte_carlo", stream=stream, delay=2.0, clock=clock)
    clock.t = 1.0
    line.update("chunk 1/3")
    line.close()
    assert stream.getvalue() == ""  # quicker than the delay: nothing, not even a newline
    clock.t = 2.5
    line.update("chunk 2/3, long text")
    clock.t = 3.0
    line.update("chunk 3/3")
    line.close()
    first, second = "monte_carlo: chunk 2/3, long text, 2.5 s", "monte_carlo: chunk 3/3, 3.0 s"
    assert stream.getvalue() == f"\r{first}\r{second.ljust(len(first))}\n"


def test_progress_line_elsewhere_is_a_line_per_interval():
    clock, stream = _Clock(), _Stream(tty=False)
    with ProgressLine("simulate", stream=stream, delay=2.0, interval=10.0, clock=clock) as line:
        for t in (1.0, 2.0, 5.0, 12.5):
            clock.t = t
            line.update(f"t={t:g}")
    assert stream.getvalue() == "simulate: t=2, 2.0 s\nsimulate: t=12.5, 12.5 s\n"


def test_progress_argument_false_true_or_a_callable(monkeypatch, capsys):
    import jaxverify._progress as progress

    monkeypatch.setattr(progress, "PROGRESS_DELAY_S", 0.0)
    progress.progress_line(False, "quiet").update("x")
    progress.progress_line(None, "quiet").close()
    line = progress.progress_line(True, "loud")
    assert isinstance(line, ProgressLine) and line.delay == 0.0
    line.update("x")
    assert capsys.readouterr().err.startswith("loud: x, ")
    made = []
    assert progress.progress_line(lambda name: made.append(name) or "line", "mine") == "line"
    assert made == ["mine"]


@pytest.mark.parametrize("delay, shown", [(0.0, True), (float("inf"), False)])
def test_validate_shows_the_monte_carlo_progress_through_the_one_line(tmp_path, capsys, x64,
                                                                     monkeypatch, delay, shown):
    """validate hands its ProgressLine to the Monte-Carlo, which writes no line of its own:
    with the delay 0 the line appears, with an infinite delay nothing does."""
    import jaxverify._progress

    monkeypatch.setattr(jaxverify._progress, "PROGRESS_DELAY_S", delay)
    code, _, err = run_cli(capsys, "validate", "--certificate", str(_stable_certificate(tmp_path)),
                           "--trust-certificate", "--samples", "200", "--steps", "50",
                           "--grid", "0", "--chunk-size", "100")
    assert code in (0, 1)
    assert ("monte_carlo: chunk 1/2, 100/200 samples x 2 varthetas, " in err) == shown, err
    assert ("monte_carlo" in err) == shown


def test_save_figure_is_atomic(tmp_path, monkeypatch):
    """A figure is written whole (the format from the suffix, not from the temporary name);
    an error or a Ctrl-C while drawing leaves the earlier file and no temporary one."""
    from matplotlib.figure import Figure

    from jaxverify.plots import save_figure

    fig = Figure()
    fig.subplots().plot([0, 1], [1, 0])
    png, svg = tmp_path / "f.png", tmp_path / "f.svg"
    assert save_figure(fig, png) == png and save_figure(fig, svg) == svg
    assert png.read_bytes().startswith(b"\x89PNG") and b"<svg" in svg.read_bytes()[:500]
    before = png.read_bytes()
    real = Figure.savefig

    def cut_short(self, fname, **kwargs):
        fname.write(before[:100])  # a truncated PNG, then the interrupt
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", cut_short)
    with pytest.raises(KeyboardInterrupt):
        save_figure(fig, png)
    assert png.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png", "f.svg"]
    monkeypatch.setattr(Figure, "savefig", real)
