"""`jaxverify simulate` in segments: the same JSON as in one call, a progress line, a Ctrl-C
between segments that keeps the steps completed (exit 130, one line), and a certificate's
network loaded once. The network is the tiny 2-4-4-1 one of tests.helpers.lqr_weights."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import pytest

from jaxverify.cli._common import EXIT_INTERRUPTED
from jaxverify.network import network_from_weights, save_weights
from tests.cli.test_cli_validate import _stable_certificate
from tests.helpers import lqr_weights, run_cli

STEPS, SEGMENT = 250, 40  # 6 full segments and one of 10 steps


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "net"
    with jax.enable_x64(True):
        save_weights(network_from_weights(lqr_weights()), path)
    return str(path)


@pytest.fixture
def segments(monkeypatch):
    """Segments of SEGMENT steps, no progress line (unless a test sets the delay), and the
    lengths of the compiled segment calls."""
    import jaxverify._progress
    import jaxverify.cli.simulate as cli_simulate
    import jaxverify.simulate as simulate

    monkeypatch.setattr(cli_simulate, "SEGMENT_STEPS", SEGMENT)
    monkeypatch.setattr(cli_simulate, "MIN_SEGMENT_STEPS", 1)
    monkeypatch.setattr(jaxverify._progress, "PROGRESS_DELAY_S", float("inf"))
    real, calls = simulate._batch_segment_jit, []

    def spy(*args, **kwargs):
        calls.append(kwargs["length"])
        if calls.count(SEGMENT) == spy.interrupt_at:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    spy.interrupt_at = None
    monkeypatch.setattr(simulate, "_batch_segment_jit", spy)
    return spy, calls


def _simulate(capsys, weights, *argv):
    return run_cli(capsys, "simulate", "--weights", weights, "--steps", str(STEPS),
                   "--vartheta", "1,3", "--x0", "0.1,0.2", *argv)


def test_segments_write_the_same_json_as_one_call(tmp_path, capsys, weights, segments):
    import jaxverify.cli.simulate as cli_simulate

    spy, calls = segments
    one = tmp_path / "one.json"
    cli_simulate.SEGMENT_STEPS = STEPS  # one call
    code, out_one, err = _simulate(capsys, weights, "--json", str(one))
    assert code == 0 and err == "" and calls == []
    cli_simulate.SEGMENT_STEPS = SEGMENT
    seg = tmp_path / "seg.json"
    code, out_seg, err = _simulate(capsys, weights, "--json", str(seg))
    assert code == 0 and err == "", err
    assert calls == [SEGMENT] * 6 + [10]
    assert json.loads(seg.read_text()) == json.loads(one.read_text())
    assert out_seg.replace(str(seg), "") == out_one.replace(str(one), "")
    records = json.loads(seg.read_text())
    assert all(r["interrupted"] is False and r["steps_completed"] == STEPS for r in records)


def test_a_ctrl_c_between_segments_keeps_the_completed_steps(tmp_path, capsys, weights,
                                                            segments):
    """Ctrl-C in the third segment: the JSON holds the first two (80 steps) of both runs,
    marked interrupted; one line on stderr says where; exit 130. Without --json, one line
    says nothing was kept."""
    spy, calls = segments
    whole = tmp_path / "whole.json"
    assert _simulate(capsys, weights, "--json", str(whole))[0] == 0
    spy.interrupt_at = 3
    calls.clear()
    js = tmp_path / "part.json"
    code, out, err = _simulate(capsys, weights, "--json", str(js))
    assert code == EXIT_INTERRUPTED and out == ""
    assert err.splitlines() == [f"interrupted: kept the first 80 of {STEPS} steps of 2 runs "
                                f"in {js}"], err
    part, full = json.loads(js.read_text()), json.loads(whole.read_text())
    assert [r["vartheta"] for r in part] == [1, 3]
    for p, f in zip(part, full):
        assert p["interrupted"] is True and p["steps_completed"] == 80 and p["steps"] == STEPS
        assert p["converged"] is None
        assert p["transmission_steps"] == [k for k in f["transmission_steps"] if k < 80]
        assert p["savings"] == 1 - p["transmissions"] / 80
    calls.clear()
    code, out, err = _simulate(capsys, weights)
    assert code == EXIT_INTERRUPTED and out == ""
    assert err.splitlines() == [f"interrupted: simulate stopped after 80 of {STEPS} steps of 2 "
                                f"runs; no --json, nothing kept"]


def test_a_long_simulation_shows_a_progress_line(capsys, weights, segments, monkeypatch):
    """Not on a terminal (pytest's capture): the first update after the delay is a line of
    its own, the next only after PROGRESS_LOG_INTERVAL_S."""
    import jaxverify._progress

    monkeypatch.setattr(jaxverify._progress, "PROGRESS_DELAY_S", 0.0)
    code, _, err = _simulate(capsys, weights)
    assert code == 0
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"simulate: {SEGMENT}/{STEPS} steps (segment 1/7) x 2 runs, "), err


def test_simulate_certificate_loads_the_network_once(tmp_path, capsys, monkeypatch):
    import jaxverify.network

    real, loads = jaxverify.network.load_weights, []

    def counting(*args, **kwargs):
        loads.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(jaxverify.network, "load_weights", counting)
    cert = _stable_certificate(tmp_path)
    js = tmp_path / "sim.json"
    code, out, err = run_cli(capsys, "simulate", "--certificate", str(cert),
                             "--trust-certificate", "--steps", "20", "--json", str(js))
    assert code == 0, err
    assert len(loads) == 1
    record = json.loads(js.read_text())[0]
    assert record["settings"]["weights"] == str(tmp_path / "net")
    assert record["settings"]["certificate_check"] == {"trusted_without_check": True}


def test_sigint_stops_a_long_simulation_between_segments(tmp_path, weights):
    """A real SIGINT while `jaxverify simulate --steps 10000000` runs (after its first
    progress line): exit 130 within seconds, no traceback, the steps completed in --json."""
    js = tmp_path / "long.json"
    argv = ["simulate", "--weights", weights, "--steps", "10000000", "--json", str(js)]
    # The entry point's code, with Ctrl-C's KeyboardInterrupt set up explicitly: a test run
    # started in the background (`make test &`, CI runners) ignores SIGINT, its children
    # inherit that and Python then installs no handler; a terminal's foreground process has it.
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"from jaxverify.cli import main; sys.exit(main({argv!r}))")
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "JAXVERIFY_CACHE_DIR": "off"})
    try:
        first = proc.stderr.readline()  # the progress line, once the run has taken 2 s
        assert first.startswith("simulate: ") and " steps (segment " in first, first
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == EXIT_INTERRUPTED, (out, err)
    assert time.monotonic() - sent < 30
    assert "Traceback" not in err and out == ""
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: kept the first ") and last.endswith(f" in {js}"), err
    record = json.loads(js.read_text())[0]
    assert record["interrupted"] is True and record["steps"] == 10_000_000
    assert 0 < record["steps_completed"] < 10_000_000
    assert record["steps_completed"] % 100_000 == 0  # whole segments
