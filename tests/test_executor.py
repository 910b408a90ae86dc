"""The executors (:mod:`jaxverify.executor`): a local Ray (2 CPUs, started once for the module)
runs a certify grid, a delta_rho search and a Monte-Carlo, and they equal the local executor's
(the same JSON lines but for timings; the same counts and per-sample arrays, bit for bit); a
task whose worker dies is resubmitted and the results are complete and equal; without Ray,
``--executor ray`` says in one line how to install it. The Ray tests skip when Ray is not
installed."""

import importlib.util
import json
import os
import sys

import jax
import numpy as np
import pytest

from tests.helpers import lqr_weights, run_cli

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed "
                                                   "(pip install jaxverify[distributed])")
TIMING_KEYS = ("timings", "seconds", "solve_time")
"""Keys of the JSON records that hold wall-clock times (differ from run to run)."""


def _strip_times(obj):
    if isinstance(obj, dict):
        return {k: _strip_times(v) for k, v in obj.items()
                if k not in TIMING_KEYS and not k.endswith("_s")}
    if isinstance(obj, list):
        return [_strip_times(v) for v in obj]
    return obj


def _differences(a, b, path=""):
    """The paths where two JSON documents differ (for the assertion messages)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str)
                for d in _differences(a.get(k), b.get(k), f"{path}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r:.60} != {b!r:.60}"]


@pytest.fixture(scope="module")
def ray_cluster():
    import ray

    started = not ray.is_initialized()
    if started:  # workers at normal priority (Ray's default nice 15 starves them under load)
        old = os.environ.get("RAY_worker_niceness")
        os.environ["RAY_worker_niceness"] = "0"
        try:
            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        finally:
            if old is None:
                os.environ.pop("RAY_worker_niceness")
            else:
                os.environ["RAY_worker_niceness"] = old
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    from jaxverify.network import network_from_weights, save_weights

    path = tmp_path_factory.mktemp("net") / "net"
    with jax.enable_x64(True):
        save_weights(network_from_weights(lqr_weights()), path)
    return path


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_the_cli_names_agree_with_the_library():
    from jaxverify.cli import _executor
    from jaxverify.executor import DEFAULT_MAX_RETRIES, EXECUTORS

    assert _executor.EXECUTOR_CHOICES == EXECUTORS
    assert _executor.DEFAULT_MAX_RETRIES == DEFAULT_MAX_RETRIES


@pytest.mark.parametrize("command, argv", [
    ("certify", ["--grid", "delta_rho=0.2,0.3"]),
    ("validate", ["--certificate", "missing.json"]),
])
def test_without_ray_executor_ray_says_how_to_install_it(capsys, monkeypatch, command, argv):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    code, out, err = run_cli(capsys, command, *argv, "--executor", "ray")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "pip install jaxverify[distributed]" in lines[0], err
    assert "--executor" in lines[0]


def test_executor_flags_need_executor_ray(capsys, small_weights):
    code, _, err = run_cli(capsys, "certify", "--weights", str(small_weights), "--grid",
                           "delta_rho=0.2", "--address", "127.0.0.1:6379")
    assert code == 2 and "--address" in err
    code, _, err = run_cli(capsys, "certify", "--weights", str(small_weights), "--executor",
                           "ray")  # a single point is not a sweep
    assert code == 2 and "--grid or --search-delta-rho" in err


def test_ray_is_imported_only_when_used():
    """Importing jaxverify and the commands, and a local executor, load no Ray."""
    import subprocess

    code = ("import sys, jaxverify, jaxverify.cli.certify, jaxverify.cli.validate, "
            "jaxverify.cli.train; list(jaxverify.make_executor('local').map(abs, [-1])); "
            "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"


def test_another_checkout_in_the_current_directory_is_refused(tmp_path):
    """Ray's workers import from the caller's current directory first: another jaxverify
    package there is refused before any task, with both paths named."""
    from jaxverify.errors import ExecutorError
    from jaxverify.executor import _check_no_shadowing_checkout

    _check_no_shadowing_checkout(str(tmp_path))  # nothing there: fine
    (tmp_path / "jaxverify").mkdir()
    (tmp_path / "jaxverify" / "__init__.py").write_text("")
    with pytest.raises(ExecutorError, match="another jaxverify package"):
        _check_no_shadowing_checkout(str(tmp_path))


def test_an_address_without_a_cluster_is_refused_at_once():
    """``--address HOST:PORT`` is probed before ``ray.init`` (which would wait a long time)."""
    import socket

    from jaxverify.errors import ExecutorError
    from jaxverify.executor import _check_reachable

    with socket.socket() as server:  # something listening: passes
        server.bind(("127.0.0.1", 0))
        server.listen()
        _check_reachable(f"127.0.0.1:{server.getsockname()[1]}")
        free = server.getsockname()[1]
    with pytest.raises(ExecutorError, match="no answer .*ray start --head"):
        _check_reachable(f"127.0.0.1:{free}", timeout=2.0)
    with pytest.raises(ExecutorError, match="HOST:PORT or auto"):
        _check_reachable("nonsense")


def test_local_executor_is_lazy_and_in_order():
    from jaxverify.executor import LocalExecutor

    calls = []
    it = LocalExecutor().map(lambda x: calls.append(x) or 2 * x, [3, 1, 2],
                             on_start=calls.append)
    assert calls == []  # nothing runs before the iterator is advanced
    assert next(it) == 6 and calls == [0, 3]
    assert list(it) == [2, 4]


GRID = ["--scheme", "periodic", "--with-sector", "--fallback", "none",
        "--grid", "delta_rho=0.2,0.3", "--grid", "delta_sigma=1.0,1.05"]


@needs_ray
def test_certify_grid_on_ray_equals_local(ray_cluster, tmp_path, capsys, small_weights):
    paths = {name: tmp_path / f"{name}.jsonl" for name in ("local", "ray")}
    for name, path in paths.items():
        code, out, err = run_cli(capsys, "certify", "--weights", str(small_weights), *GRID,
                                 "--executor", name, "--json", str(path))
        assert code == 0, err
        assert "[4/4]" in out
    local, ray_ = _lines(paths["local"]), _lines(paths["ray"])
    assert [r["point"] for r in ray_] == [
        {"delta_rho": 0.2, "delta_sigma": 1.0}, {"delta_rho": 0.2, "delta_sigma": 1.05},
        {"delta_rho": 0.3, "delta_sigma": 1.0}, {"delta_rho": 0.3, "delta_sigma": 1.05}]
    assert all(r["certificate"]["verified"] for r in ray_)
    assert _differences(_strip_times(ray_), _strip_times(local)) == []
    P_ray = np.array(ray_[3]["certificate"]["P1"])
    assert P_ray.dtype == np.float64 and np.array_equal(P_ray, local[3]["certificate"]["P1"])


@needs_ray
def test_certify_search_on_ray_writes_the_local_lines(ray_cluster, tmp_path, capsys,
                                                      small_weights):
    paths = {name: tmp_path / f"{name}.jsonl" for name in ("local", "ray")}
    for name, path in paths.items():
        code, out, err = run_cli(capsys, "certify", "--weights", str(small_weights),
                                 "--scheme", "periodic", "--with-sector", "--fallback", "none",
                                 "--search-delta-rho", "0.2,0.4", "--search-tol", "0.1",
                                 "--executor", name, "--json", str(path))
        assert code == 0, err
    local, ray_ = _lines(paths["local"]), _lines(paths["ray"])
    assert ray_[-1]["kind"] == "search" and ray_[-1]["evaluations"] == len(ray_) - 1
    assert _differences(_strip_times(ray_), _strip_times(local)) == []


def _mc_setup():
    from jaxverify import DynamicEventTrigger, network_from_weights, pendulum

    loop, net = pendulum(), network_from_weights(lqr_weights(), u_max=0.7)
    trig = DynamicEventTrigger(vartheta=2, eps1=0.003, eps2=0.002, mu=0.05, g=500.0,
                               Xi1=np.eye(2), Xi2=np.eye(2), alpha0=0.0)
    return loop, net, trig, np.array([[20.0, 1.5], [1.5, 0.5]])


@needs_ray
def test_monte_carlo_on_ray_equals_local_though_a_worker_dies(ray_cluster, tmp_path):
    """4 chunks as Ray tasks, the third's first worker killed mid-run: it is resubmitted, and
    the report equals the local one (counts, samples, per-run summaries, bit for bit)."""
    import functools

    from jaxverify.executor import RayExecutor
    from jaxverify.validation import monte_carlo

    marker, seen = tmp_path / "died-once", []

    def dies_once(fn, item):  # (nested: pickled by value, the workers cannot import tests)
        """``fn(item)``; the first attempt of item 2 kills its worker, leaving ``marker``."""
        if item == 2 and not marker.exists():
            marker.write_text("died")
            os._exit(1)
        return fn(item)

    class DiesOnce(RayExecutor):
        def map(self, fn, items, **kw):
            return super().map(functools.partial(dies_once, fn), items, **kw)

    reports = {}
    with jax.enable_x64(True):
        loop, net, trig, P1 = _mc_setup()
        executor = DiesOnce(max_retries=2, max_in_flight=3,
                            on_retry=lambda *a: seen.append(a[:3]))
        for name, ex in (("local", None), ("ray", executor)):
            reports[name] = monte_carlo(loop, net, trig, P1, key=jax.random.key(7),
                                        samples=400, steps=150, varthetas=[1, 3], p_bar=0.35,
                                        phi=0.73, chunk_size=100, keep_runs=True, executor=ex)
    assert marker.exists()
    assert executor.retries == [(2, 1, "WorkerCrashedError")] and seen == [(2, 4, 1)]
    stats = executor.stats[-1]
    assert stats["tasks"] == 4 and stats["result_bytes"] > 0  # 400 samples / 100 per chunk
    local, ray_ = reports["local"], reports["ray"]
    assert ray_.samples_completed == 400 and ray_.runs == local.runs == 800
    assert ray_.converged_fraction == local.converged_fraction
    for name in ("diverged", "not_converged", "x1_range", "preactivation", "alpha_negative"):
        assert getattr(ray_, name).count == getattr(local, name).count, name
    assert ray_.x0s.dtype == np.float64 and np.array_equal(ray_.x0s, local.x0s)
    for field in ("x_final", "transmissions", "max_abs_x"):
        assert np.array_equal(np.asarray(getattr(ray_.summary, field)),
                              np.asarray(getattr(local.summary, field))), field
    assert ray_.transmissions_mean == local.transmissions_mean > 0


@needs_ray
def test_empirical_roa_and_falsifier_on_ray_equal_local(ray_cluster):
    """The empirical RoA's chunks (rounds of growth and the final grid, 3+ chunks each) and
    the falsifier's vartheta groups as Ray tasks: the same masks, boxes, scores and
    counterexamples as the local run, bit for bit."""
    from jaxverify.executor import RayExecutor
    from jaxverify.validation import empirical_roa, falsify

    out = {}
    with jax.enable_x64(True):
        loop, net, trig, P1 = _mc_setup()
        P = np.zeros((loop.z, loop.z))
        P[:2, :2] = P1
        for name, ex in (("local", None), ("ray", RayExecutor(max_in_flight=4))):
            roa = empirical_roa(loop, net, trig, P1, grid=11, steps=120, varthetas=[1, 3],
                                chunk_size=15, max_rounds=2, p_bar=0.35, phi=0.73,
                                executor=ex)
            fal = falsify(loop, net, trig, P, P1, key=jax.random.key(3), starts=12,
                          iterations=4, steps=60, varthetas=[1, 3], p_bar=0.35, phi=0.73,
                          executor=ex)
            out[name] = roa, fal
            if ex is not None:  # the rings' 40 points, the grid's 121, the 2 varthetas
                tasks = [s["tasks"] for s in ex.stats]
                assert len(tasks) >= 3 and set(tasks[:-2]) == {3} and tasks[-2:] == [9, 2]
    (roa_l, fal_l), (roa_r, fal_r) = out["local"], out["ray"]
    assert roa_r.rounds == roa_l.rounds and np.array_equal(roa_r.box, roa_l.box)
    assert np.array_equal(roa_r.mask, roa_l.mask) and roa_l.mask.any()
    assert np.array_equal(roa_r.valid_mask, roa_l.valid_mask)
    assert roa_r.area == roa_l.area and roa_r.valid_area == roa_l.valid_area
    assert fal_r.best_violation == fal_l.best_violation and fal_l.best_violation
    assert fal_r.flagged_starts == fal_l.flagged_starts and fal_r.starts == fal_l.starts == 12
    assert [(c.score, c.vartheta, c.value) for c in fal_r.counterexamples] == [
        (c.score, c.vartheta, c.value) for c in fal_l.counterexamples]


@needs_ray
def test_retries_are_bounded_and_errors_come_in_order(ray_cluster):
    from jaxverify.errors import ExecutorError
    from jaxverify.executor import RayExecutor, TaskFailure

    def always_dies(i):
        if i == 1:
            os._exit(1)
        return i

    executor = RayExecutor(max_retries=0, on_retry=lambda *a: None)
    out = list(executor.map(always_dies, range(3), failures="return"))
    assert out[0] == 0 and out[2] == 2
    assert isinstance(out[1], TaskFailure) and out[1].index == 1 and out[1].attempts == 1
    with pytest.raises(ExecutorError, match="task 2/3"):
        list(executor.map(always_dies, range(3)))

    def raises(i):
        if i == 1:
            raise ValueError(f"bad item {i}")
        return i

    it = executor.map(raises, range(3))
    assert next(it) == 0  # the results before the failing item come first, as locally
    with pytest.raises(ValueError, match="bad item 1"):
        next(it)
