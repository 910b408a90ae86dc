"""``jaxverify train --quick`` end to end (issue 12): the certified area grows over the
imitation-only network's, the final certificate (computed anew) verifies, passes ``jaxverify
check`` and survives a small validation; Ctrl-C keeps the checkpoint and ``--resume`` continues;
bad input is one line naming the flag."""

import json
import shutil

import pytest

import jaxverify.cli.train as train_cli
import jaxverify.training.certified as certified_module
from tests.helpers import run_cli

QUICK_STEPS = 6


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One quick run shared by the tests (about a minute)."""
    from jaxverify.cli import main

    out = tmp_path_factory.mktemp("train") / "quick"
    code = main(["train", "--quick", "--out", str(out)])
    return code, out


def _interrupt_call(monkeypatch, module, name: str, n: int) -> None:
    """``module.name`` raises KeyboardInterrupt (as a Ctrl-C would) at its ``n``-th call."""
    real, calls = getattr(module, name), []

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) == n:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(module, name, interrupted)


def _count_calls(monkeypatch, module, name: str) -> list:
    """``module.name`` counted: the list grows by one per call."""
    real, calls = getattr(module, name), []

    def counted(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(module, name, counted)
    return calls


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_quick_training_grows_the_certified_area(quick_run, capsys):
    code, out = quick_run
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    imitation, trained = summary["rows"]
    assert imitation["status"] == "verified" and trained["status"] == "verified"
    assert trained["sound"] is True and trained["validation"] == "survived"
    # the trained weights are not the imitation's (an earlier quick config's steps all left the
    # MSE budget, so the best step was the first and the two areas differed by 1e-6, the
    # solver's noise), and the gain is well above that noise (about 5 % in 6 steps)
    assert trained["rms_u_change_on_imitation_ellipse"] > 1e-3
    assert trained["area"] > 1.02 * imitation["area"]
    assert len(_lines(out / "log.jsonl")) == QUICK_STEPS
    # the plant's viability kernel bounds both certificates; none of their states lies outside
    kernel = summary["viability_kernel"]
    assert kernel["grid"] == [101, 101] and kernel["settled"]
    assert kernel["certified_states_outside"] == 0
    for row in (imitation, trained):
        assert 0 < row["area_to_kernel"] < 1
        assert row["area_to_kernel"] == pytest.approx(row["area"] / kernel["area"], rel=1e-12)
    for name in ("dataset.npz", "dataset.json", "imitation/W1.csv", "weights/W1.csv",
                 "weights.npz", "certificate.json", "certificate_imitation.json",
                 "validation.json", "pareto.json", "training.png", "ellipses.png", "pareto.png",
                 "checkpoint.msgpack", "best.npz", "final_state.json"):
        assert (out / name).exists(), name
    code, text, _ = run_cli(capsys, "check", str(out / "certificate.json"))
    assert code == 0, text
    final = json.loads((out / "certificate.json").read_text())
    assert set(final["solver"]["dual_trace"]) == set(final["lmi_max_eig"])  # one per LMI
    # the sweep certifies with the final certificate's objective: its point at the trained
    # trigger is the final certificate; each point's certificate is kept and re-checks
    points = json.loads((out / "pareto.json").read_text())["points"]
    same = [p for p in points if p["eps1"] == summary["trained"]["eps1"]
            and p["xi_ratio"] == final["settings"]["xi_ratio"]]
    assert len(same) == 1 and same[0]["area"] == pytest.approx(trained["area"], rel=1e-9)
    for p in points:
        if p["status"] == "verified":
            code, text, _ = run_cli(capsys, "check", str(out / p["certificate"]))
            assert code == 0, text


def test_ctrl_c_keeps_the_checkpoint_and_resume_continues(quick_run, tmp_path, monkeypatch,
                                                         capsys):
    _, done = quick_run
    out = tmp_path / "run"
    out.mkdir()
    for name in ("dataset.npz", "dataset.json"):
        shutil.copy(done / name, out / name)
    shutil.copytree(done / "imitation", out / "imitation")
    real_step = certified_module._step
    _interrupt_call(monkeypatch, certified_module, "_step", 3)
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "certified")
    assert code == 130 and "--resume" in err and "Traceback" not in err
    assert json.loads((out / "checkpoint.json").read_text())["step"] == 2
    assert len(_lines(out / "log.jsonl")) == 2
    monkeypatch.setattr(certified_module, "_step", real_step)
    code, text, _ = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                            "certified", "--resume")
    assert code == 0 and "resuming at step 2" in text
    log = _lines(out / "log.jsonl")
    assert [r["step"] for r in log] == list(range(1, QUICK_STEPS + 1))
    # the same steps as the uninterrupted run
    whole = _lines(done / "log.jsonl")
    for key in ("status", "area", "term"):  # status and values (area None when not verified)
        got, want = log[-1][key], whole[-1][key]
        assert got == (want if isinstance(want, str) or want is None
                       else pytest.approx(want, rel=1e-6)), key


def test_ctrl_c_in_the_final_stage_keeps_what_it_finished_and_resume_continues(
        quick_run, tmp_path, monkeypatch, capsys):
    import jaxverify.training.codesign as codesign

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    real_member = codesign._sweep_member
    _interrupt_call(monkeypatch, codesign, "_sweep_member", 2)
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "final")
    assert code == 130 and "Traceback" not in err
    # the validation's empirical RoA line, as validate prints it, with the largest ellipses
    from jaxverify.cli.validate import roa_line

    roa = json.loads((out / "validation.json").read_text())["empirical_roa"]
    line = f"  {roa_line(roa)}"
    assert line in text.splitlines() and "largest centred ellipse in the valid set" in line
    sweep = json.loads((out / "pareto.json").read_text())
    assert sweep["complete"] is False and len(sweep["points"]) == 1  # the first member's
    first = json.loads((done / "pareto.json").read_text())
    assert first["complete"] is True and len(first["points"]) > 1
    assert sweep["points"][0] == first["points"][0]
    if sweep["points"][0]["status"] == "verified":
        code, text, _ = run_cli(capsys, "check", str(out / sweep["points"][0]["certificate"]))
        assert code == 0, text
    assert "--stage final --resume continues" in err

    # --resume continues: the certificates (checked again), the validation and the finished
    # point are kept; an altered certificate is not believed, but computed again
    import jaxverify.training
    import jaxverify.validation

    imitation = json.loads((out / "certificate_imitation.json").read_text())
    imitation["P"][0][0] *= 1.5
    (out / "certificate_imitation.json").write_text(json.dumps(imitation))
    monkeypatch.setattr(codesign, "_sweep_member", real_member)
    certified, members, validations = (_count_calls(monkeypatch, module, name) for module, name in
                                       ((jaxverify.training, "certify"),
                                        (codesign, "_sweep_member"),
                                        (jaxverify.validation, "validate_certificate")))
    code, text, _ = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "final",
                            "--resume")
    assert code == 0, text
    assert len(certified) == 1 and len(validations) == 0  # the imitation's certificate only
    assert len(members) == len(first["points"]) - 1
    assert "kept from the interrupted run, checked again" in text
    assert line in text.splitlines()  # the kept validation's line
    resumed = json.loads((out / "pareto.json").read_text())
    assert resumed["complete"] is True and resumed["points"] == first["points"]
    assert (json.loads((out / "summary.json").read_text())["rows"]
            == json.loads((done / "summary.json").read_text())["rows"])
    assert (json.loads((out / "certificate_imitation.json").read_text())["P"]
            == json.loads((done / "certificate_imitation.json").read_text())["P"])


def test_a_final_certificate_computed_anew_is_validated_anew(quick_run, tmp_path, monkeypatch,
                                                            capsys):
    import jaxverify.validation

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    doc = json.loads((out / "certificate.json").read_text())
    doc["P"][0][0] *= 1.5  # no longer what the check rebuilds
    (out / "certificate.json").write_text(json.dumps(doc))
    _interrupt_call(monkeypatch, jaxverify.validation, "validate_certificate", 1)
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "final",
                              "--resume")
    assert code == 130 and "Traceback" not in err  # the validation ran again (and was stopped)
    lines = {line.split(":")[0]: line for line in text.splitlines() if ": " in line}
    assert "kept" not in lines["final certificate (from scratch)"]  # computed anew
    assert "kept from the interrupted run" in lines["imitation-only certificate"]
    assert (json.loads((out / "certificate.json").read_text())["P"]
            == json.loads((done / "certificate.json").read_text())["P"])


def test_the_final_stage_certifies_with_its_saturation_rounds(quick_run, tmp_path,
                                                              monkeypatch, capsys):
    import jaxverify.training

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    real, rounds = jaxverify.training.certify, []

    def recorded(*args, **kw):
        rounds.append(kw.get("saturation_rounds"))
        if len(rounds) == 2:  # the imitation-only certificate: enough seen
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(jaxverify.training, "certify", recorded)
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "final",
                              "--resume", "--saturation-rounds", "3")
    assert code == 130 and "Traceback" not in err
    assert rounds == [3, 3]
    line, = [t for t in text.splitlines() if t.startswith("final certificate (from scratch)")]
    assert "; binding: " in line  # what limits it, from the duals (certify's line)
    assert "weakest controller" not in line  # the local sector: no (gs1), no phrase


def test_resume_with_other_inputs_starts_the_final_stage_anew(quick_run, tmp_path,
                                                              monkeypatch, capsys):
    import jaxverify.training

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    key = json.loads((out / "final_state.json").read_text())["key"]
    _interrupt_call(monkeypatch, jaxverify.training, "certify", 1)
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "final",
                              "--resume", "--validate-samples", "300")
    assert code == 130 and "Traceback" not in err
    assert "starting it anew" in text
    assert not (out / "pareto.json").exists() and not (out / "certificate.json").exists()
    assert json.loads((out / "final_state.json").read_text())["key"] != key


@pytest.mark.parametrize("argv, config, flag", [
    (["--lam", "-1"], None, "--lam"),
    (["--bounds", "alpha"], None, "--bounds"),
    (["--saturation", "ignore"], None, "--saturation"),
    (["--widths", "8,0"], None, "--widths"),
    (["--eps1", "2"], None, "--eps1"),
    (["--kernel", "5"], None, "--kernel"),
    (["--saturation-rounds", "0"], None, "--saturation-rounds"),
    ([], "saturation_rounds = 51\n", "--saturation-rounds"),
    (["--stage", "final"], None, "--stage"),
    (["--stage", "certified", "--resume"], None, "--resume"),
    (["--stage", "expert", "--resume"], None, "--resume"),
    ([], "lam = 0.1\nlamda = 2\n", "--config"),
    ([], "steps = 'many'\n", "--steps"),
    ([], "lam = [1,\n", "--config"),
    # refused before any work (each was accepted, or failed after the expert ran, or a traceback)
    (["--steps", "0"], None, "--steps"),
    (["--widths", "8,,8"], None, "--widths"),
    (["--seed", "-1"], None, "--seed"),
    (["--seed", "18446744073709551616"], None, "--seed"),
    (["--vartheta-max", "100000"], None, "--vartheta-max"),
    (["--horizon", "5000"], None, "--horizon"),
    (["--mu", "1"], None, "--mu"),
    (["--g", "1"], None, "--g"),
    (["--xi-ratio", "nan"], None, "--xi-ratio"),
    (["--mse-budget", "0"], None, "--mse-budget"),
    (["--mse-constraint", "penalty"], None, "--mse-constraint"),
    (["--patience", "-1"], None, "--patience"),
    ([], "patience = 2.5\n", "--patience"),
    (["--settings-learning-rate", "-1"], None, "--settings-learning-rate"),
    (["--activation", "foo"], None, "--activation"),
    (["--box", "inf,1"], None, "--box"),
    (["--phi", "0"], None, "--phi"),
    (["--phi", "one"], None, "--phi"),
    (["--phi", "4"], None, "--phi"),
    (["--phi", "1", "--system", "{tmp}/text.txt"], None, "--phi"),
    (["--pareto-eps-scales", "0"], None, "--pareto-eps-scales"),
    (["--pareto-xi-ratios", "-1"], None, "--pareto-xi-ratios"),
    (["--init-weights", "{tmp}/missing"], None, "--init-weights"),
    (["--init-weights", "{tmp}/text.txt"], None, "--init-weights"),
    (["--init-weights", "{tmp}/w44.npz"], None, "--init-weights"),
    (["--stage", "final", "--resume"], None, "--resume"),
    (["--out", ""], None, "--out"),
    (["--out", "{tmp}/text.txt"], None, "--out"),
    (["--out", "{tmp}/text.txt/sub"], None, "--out"),
    ([], "steps = 1.5\n", "--steps"),
    ([], "steps = true\n", "--steps"),
    ([], "steps = [6]\n", "--steps"),
    ([], "steps = inf\n", "--steps"),
    ([], "expert = ['mpc']\n", "--expert"),
    ([], "widths = [[8], [8]]\n", "--widths"),
    ([], "mu = nan\n", "--mu"),
    ([], "seed = 18446744073709551616\n", "--seed"),
    ([], "mse-floor = 1e-3\nmse_floor = 1e-3\n", "--config"),
    ([], "quick = true\n", "--config"),
    ([], b"\xff\xfe\x00", "--config"),
])
def test_bad_input_is_one_line_naming_the_flag(tmp_path, capsys, argv, config, flag):
    import numpy as np

    (tmp_path / "text.txt").write_text("not weights\n")
    np.savez(tmp_path / "w44.npz", W1=np.ones((4, 2)), W2=np.ones((4, 4)), W3=np.ones((1, 4)))
    argv = [a.format(tmp=tmp_path) for a in argv]
    if config is not None:
        toml = tmp_path / "train.toml"
        toml.write_bytes(config) if isinstance(config, bytes) else toml.write_text(config)
        argv = [*argv, "--config", str(toml)]
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(tmp_path / "out"), *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], err
    assert not (tmp_path / "out").exists()  # refused before any work: nothing made


def test_phi_sets_the_pendulums_iqc_range_and_the_experts_box():
    import argparse

    from jaxverify.cli.train import _cert_settings, _loop, resolve

    def cfg(*argv):
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        train_cli.add_parser(sub)
        return resolve(parser.parse_args(["train", "--out", "x", *argv]))

    default, wide = cfg(), cfg("--phi", "1.1")
    assert default["box"] == (0.73, 6.0) and _loop(default).plant.nu_bound == 0.73
    assert wide["box"] == (1.1, 6.0) and _loop(wide).plant.nu_bound == 1.1
    assert _cert_settings(wide).phi == 1.1
    assert cfg("--phi", "1.1", "--box", "0.5,3")["box"] == (0.5, 3.0)  # an explicit box stays
    # the wider range's IQC is another one (the slope of x - sin x on |x1| <= phi), not a label
    import numpy as np

    assert not np.allclose(np.asarray(_loop(wide).C), np.asarray(_loop(default).C))
    assert dict(_loop(wide).system.kwargs)["phi"] == 1.1  # recorded: a check rebuilds it


def test_init_weights_of_other_widths_are_refused(quick_run, tmp_path, capsys):
    _, done = quick_run
    out = tmp_path / "run"
    out.mkdir()
    for name in ("dataset.npz", "dataset.json"):
        shutil.copy(done / name, out / name)
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage", "imitate",
                           "--widths", "16,16", "--init-weights", str(done / "imitation"))
    assert code == 2 and "16" in err and len(err.strip().splitlines()) == 1, err


def test_the_expected_value_is_named_without_a_dangling_comma():
    assert train_cli._expected(train_cli._ratio, None) == "a number or none"
    assert train_cli._expected(train_cli._ratio, 1.5) == "a number or none, like 1.5"
    assert train_cli._expected(train_cli._ratios, None) == "comma-separated numbers or none"


def test_resume_refuses_other_settings_and_reads_an_older_checkpoint(quick_run, tmp_path,
                                                                     capsys):
    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                           "certified", "--resume", "--mse-constraint", "projection")
    assert code == 2 and "--mse-constraint projection (checkpoint: dual)" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    # a checkpoint from before --mse-constraint existed held the budget by the dual weight
    meta = json.loads((out / "checkpoint.json").read_text())
    del meta["config"]["mse_constraint"], meta["config"]["patience"]  # nor --patience
    (out / "checkpoint.json").write_text(json.dumps(meta))
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                              "certified", "--resume")
    assert code == 0 and f"resuming at step {QUICK_STEPS}" in text, err
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                           "certified", "--resume", "--mse-constraint", "projection")
    assert code == 2 and "--mse-constraint projection (checkpoint: dual)" in err
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                           "certified", "--resume", "--patience", "3")
    assert code == 2 and "--patience 3 (checkpoint: 0)" in err


def test_a_checkpoint_of_an_older_state_is_refused_naming_what_it_lacks(quick_run, tmp_path,
                                                                        capsys):
    from flax import serialization

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    saved = serialization.msgpack_restore((out / "checkpoint.msgpack").read_bytes())
    for key in ("best_score", "best", "best_p1_weight", "since_best"):  # before --patience
        del saved[key]
    (out / "checkpoint.msgpack").write_bytes(serialization.msgpack_serialize(saved))
    code, _, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                           "certified", "--resume")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "--resume" in err and "without best_score, best, best_p1_weight, since_best" in err
    assert "drop --resume" in err


def test_the_expert_line_counts_the_states_without_an_action_by_status(tmp_path, capsys):
    out = tmp_path / "expert"
    code, text, err = run_cli(capsys, "train", "--stage", "expert", "--out", str(out),
                              "--samples", "300", "--phi", "2", "--box", "2,6")
    assert code == 0, err
    counts = json.loads((out / "dataset.json").read_text())["settings"]["status_counts"]
    line = next(t for t in text.splitlines() if t.startswith("expert: "))
    without = 300 - counts["optimal"]
    assert without > 0 and f"{without} without one, " in line
    for status, count in counts.items():
        assert (f", {count} {status}" in line) == (status != "optimal"), line


def test_the_clis_choices_are_the_librarys():
    """``train``'s checks name the values the library takes (the CLI keeps its own copy so
    that ``--help`` loads no JAX): a value added to one and not the other fails here."""
    from jaxverify.bounds import BOUNDS_METHODS
    from jaxverify.certificates import saturation

    assert set(train_cli.CHOICES) == {"expert", "region_radii", "bounds", "saturation",
                                      "mse_constraint", "term"}
    assert set(train_cli.CHOICES["region_radii"]) == set(certified_module.REGION_RADII)
    assert set(train_cli.CHOICES["bounds"]) == set(BOUNDS_METHODS)
    assert set(train_cli.CHOICES["saturation"]) == set(certified_module.SATURATIONS)
    assert set(train_cli.CHOICES["mse_constraint"]) == set(certified_module.MSE_CONSTRAINTS)
    assert set(train_cli.CHOICES["term"]) == set(certified_module.TERMS)
    defaults = {name: default for name, _, default, *_ in train_cli.SETTINGS}
    assert defaults["saturation_rounds"] == saturation.ROUNDS
    assert train_cli.SATURATION_MAX_ROUNDS == saturation.MAX_ROUNDS


def test_the_kernel_is_left_out_where_it_does_not_apply(capsys):
    """--kernel on a plant of other than two states (or without a range or input bound): a
    line saying why and how to leave it out, no kernel; --kernel 0 or no certificate: none."""
    from types import SimpleNamespace

    from jaxverify.cli._train_final import _viability_kernel

    cert = SimpleNamespace(verified=True)
    loop3 = SimpleNamespace(n=3, plant=SimpleNamespace(nu_bound=1.0))
    net = SimpleNamespace(u_max=0.7)
    assert _viability_kernel(201, cert, loop3, net) is None
    out = capsys.readouterr().out
    assert "not estimated" in out and "3 states" in out and "--kernel 0" in out
    loop2 = SimpleNamespace(n=2, plant=SimpleNamespace(nu_bound=None))
    assert _viability_kernel(201, cert, loop2, net) is None
    assert "not estimated" in capsys.readouterr().out
    assert _viability_kernel(0, cert, loop3, net) is None
    assert _viability_kernel(201, SimpleNamespace(verified=False), loop3, net) is None
    assert capsys.readouterr().out == ""


def test_patience_backtracks_and_says_when(quick_run, tmp_path, capsys):
    """--patience 1 with a large step (the quick network's MSE leaves its floor budget): the
    steps that went back are printed as the log records them, the step after each certifies
    the best area before it again (to the solver's accuracy), and the checkpoint names the
    best step."""
    import numpy as np

    _, done = quick_run
    out = tmp_path / "run"
    shutil.copytree(done, out)
    code, text, err = run_cli(capsys, "train", "--quick", "--out", str(out), "--stage",
                              "certified", "--patience", "1", "--learning-rate", "0.1",
                              "--search-delta-rho", "false")
    assert code == 0, err
    records = _lines(out / "log.jsonl")
    went_back = [r["step"] for r in records if r.get("backtrack")]
    assert went_back and f"backtracked after steps {','.join(map(str, went_back))};" in text
    best_area = -np.inf
    for before, after in zip(records, records[1:]):
        if before["best"]:
            best_area = before["area"]
        if before.get("backtrack"):  # the best step's P1 is feasible again: the solve gives
            # at least its area, to the IPM's stopping accuracy (its gap and stagnation tests)
            assert after["area"] >= best_area * (1 - 1e-4)
            assert after["lr_scale"] == before["lr_scale"] / 2
    last_best = max((r for r in records if r["best"]), key=lambda r: r["step"])
    meta = json.loads((out / "checkpoint.json").read_text())
    assert meta["best"]["step"] == last_best["step"] and meta["best"]["area"] == last_best["area"]
    assert last_best["area"] == max(r["area"] for r in records if r["best"])
