"""The checker (:func:`jaxverify.check_certificate`, ``jaxverify check``): a certificate file
is believed only after its problem is rebuilt and every LMI re-evaluated; each edited field is
named. Small networks (tests.helpers.lqr_weights), one solve per scheme (module fixtures)."""

import copy
import json

import jax
import numpy as np
import pytest

from jaxverify import Certificate, check_certificate, network_from_weights, pendulum, save_weights
from jaxverify.certificates import (
    certify_event_triggered, rebuild_problem, certify_self_triggered, certify_time_triggered,
)
from tests.helpers import lqr_weights, run_cli

ETC = dict(eps1=0.003, eps2=0.002, vartheta_min=1, vartheta_max=3, delta_rho=0.3)


def _net(seed=0, u_max=0.7, widths=(4, 4)):
    return network_from_weights(lqr_weights(seed, widths=widths), u_max=u_max)


@pytest.fixture(scope="module")
def certificates():
    """Verified sound etc / stc / periodic and paper-profile etc certificates, as JSON docs."""
    with jax.enable_x64(True):
        net = _net()
        out = {
            "etc": certify_event_triggered(pendulum(with_sector=True), net, **ETC),
            "etc_paper": certify_event_triggered(pendulum(profile="paper", with_sector=True), net,
                                                 profile="paper", delta_sigma=1.0, **ETC),
            "stc": certify_self_triggered(pendulum(with_sector=True), net, delta_rho=0.3, s_max=2,
                                          xi_ratio=1.0),
            "periodic": certify_time_triggered(pendulum(with_sector=True), net, delta_rho=0.3),
        }
    for name, cert in out.items():
        assert cert.verified, (name, cert.message)
    return {name: cert.to_json_dict() for name, cert in out.items()}


def _check(doc, net=None):
    with jax.enable_x64(True):
        cert = Certificate.from_json_dict(doc)
        return check_certificate(cert, _net() if net is None else net, doc=doc)


@pytest.mark.parametrize("name", ["etc", "etc_paper", "stc", "periodic"])
def test_an_untouched_certificate_passes(certificates, name):
    report = _check(certificates[name])
    assert report.ok, report.failures
    assert set(report.lmi_max_eig) == set(certificates[name]["lmi_max_eig"])
    assert report.seconds < 60


def _edit(doc, path, fn):
    """A deep copy of ``doc`` with ``doc[path...] = fn(old)``."""
    out = copy.deepcopy(doc)
    *head, last = path
    target = out
    for key in head:
        target = target[key]
    target[last] = fn(target[last])
    return out


def _scaled(factor):
    return lambda m: (np.asarray(m) * factor).tolist()


TAMPER = [
    # (name, scheme, edits, fragment of the first failure)
    ("P shrunk, region grown", "etc",
     [(("variables", "P"), _scaled(0.85)), (("settings", "delta_rho"), lambda v: 0.5)],
     "float64 check"),
    ("Xi1 x 100", "etc", [(("variables", "Xi1"), _scaled(100.0))], "float64 check"),
    ("P entry edited (not symmetric)", "etc",
     [(("variables", "P"), lambda m: [[m[0][0], m[0][1] * 1.01, *m[0][2:]], *m[1:]])],
     "not symmetric"),
    ("paper certificate claims sound", "etc_paper",
     [(("sound",), lambda v: True), (("unsound_reasons",), lambda v: [])],
     "recorded as sound"),
    ("ellipsoid edited", "etc", [(("ellipsoid", "P1"), _scaled(0.5))], "ellipsoid.P1"),
    ("top-level P1 edited", "etc", [(("P1",), _scaled(0.5))], "P1 in the file"),
    ("area edited", "etc", [(("area",), lambda a: 2 * a)], "area in the file"),
    ("margin edited", "etc",
     [(("lmi_max_eig", "region_1"), lambda v: -1.0)], "lmi_max_eig['region_1']"),
    ("s_max edited", "stc", [(("settings", "s_max"), lambda v: 5)], "lmi_max_eig names"),
    ("vartheta_max edited", "etc", [(("settings", "vartheta_max"), lambda v: 5)], ""),
    ("hash removed", "periodic", [(("settings", "network_sha256"), lambda v: None)],
     "no network_sha256"),
    ("stc Xi2 x 1e3", "stc", [(("variables", "Xi2"), _scaled(1e3))], ""),
    ("claim widened", "etc", [(("claim", "relies_on", "phi"), lambda v: 1.0)], "claim differs"),
    ("claim of any interval", "etc", [(("claim", "sampling", "vartheta_max"), lambda v: 50)],
     "claim differs"),
]


@pytest.mark.parametrize("label, scheme, edits, fragment", TAMPER, ids=[t[0] for t in TAMPER])
def test_each_edit_is_named(certificates, label, scheme, edits, fragment):
    doc = certificates[scheme]
    for path, fn in edits:
        doc = _edit(doc, path, fn)
    report = _check(doc)
    assert not report.ok, label
    assert fragment in " | ".join(report.failures), report.failures


def test_an_infeasible_certificate_with_status_flipped_and_variables_copied_in(certificates):
    with jax.enable_x64(True):
        infeasible = certify_event_triggered(pendulum(with_sector=True), _net(), **{
            **ETC, "delta_rho": 5.0})
    assert not infeasible.verified
    doc = infeasible.to_json_dict()
    source = certificates["etc"]
    for key in ("variables", "lmi_max_eig", "variable_margins", "ellipsoid", "P", "P1", "Xi1",
                "Xi2", "trace_P1", "area", "volume"):
        doc[key] = source[key]
    doc.update(status="verified", verified=True)
    report = _check(doc)
    assert not report.ok and "float64 check" in " | ".join(report.failures)


def test_another_network_is_named(certificates):
    other = _check(certificates["etc"], net=_net(seed=1))
    assert not other.ok and "network differs" in other.first_failure
    wider = _check(certificates["etc"], net=_net(widths=(5, 4)))
    assert not wider.ok and "network" in wider.first_failure
    no_saturation = _check(certificates["etc"], net=_net(u_max=None))
    assert not no_saturation.ok


def test_a_certificate_without_a_certificate_is_not_checked(certificates):
    doc = dict(certificates["etc"], status="infeasible", verified=False)
    report = _check(doc)
    assert not report.ok and "status is 'infeasible'" in report.first_failure


def test_jaxverify_check_command(certificates, tmp_path, capsys):
    with jax.enable_x64(True):
        save_weights(_net(), tmp_path / "net")  # float64, as certified
    good = tmp_path / "good.json"
    good.write_text(json.dumps(certificates["etc"]))
    code, out, err = run_cli(capsys, "check", str(good), "--weights", str(tmp_path / "net"))
    assert code == 0 and out.startswith("check: passed"), (out, err)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_edit(certificates["etc"], ("variables", "Xi1"), _scaled(100.0))))
    code, out, _ = run_cli(capsys, "check", str(bad), "--weights", str(tmp_path / "net"))
    assert code == 1 and out.startswith("check FAILED: float64 check")
    code, _, err = run_cli(capsys, "check", str(tmp_path / "missing.json"))
    assert code == 2 and "cannot read" in err
    save_weights(_net(), tmp_path / "net32")  # the same weights rounded to float32
    code, out, _ = run_cli(capsys, "check", str(good), "--weights", str(tmp_path / "net32"))
    assert code == 1 and "network differs" in out


def test_validate_and_simulate_refuse_an_edited_certificate(certificates, tmp_path, capsys):
    """An untouched certificate is re-checked and used; each of the issue's edits (P x 0.85
    with delta_rho 0.1 -> 0.3 here 0.3 -> 0.5, Xi1 x 100, a paper certificate relabelled
    sound) is refused by validate and by simulate --certificate with exit code 3."""
    with jax.enable_x64(True):
        save_weights(_net(), tmp_path / "net")
    weights = str(tmp_path / "net")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(certificates["etc"]))
    code, out, err = run_cli(capsys, "validate", "--certificate", str(good), "--weights", weights,
                             "--samples", "20", "--steps", "50", "--grid", "0")
    assert code in (0, 1) and "re-checked in" in out, err
    edits = {
        "shrunk": _edit(_edit(certificates["etc"], ("variables", "P"), _scaled(0.85)),
                        ("settings", "delta_rho"), lambda v: 0.5),
        "xi1": _edit(certificates["etc"], ("variables", "Xi1"), _scaled(100.0)),
        "sound": _edit(_edit(certificates["etc_paper"], ("sound",), lambda v: True),
                       ("unsound_reasons",), lambda v: []),
    }
    for name, doc in edits.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(doc))
        for argv in (("validate", "--certificate", str(path), "--samples", "20", "--steps", "50",
                      "--grid", "0"),
                     ("simulate", "--certificate", str(path), "--steps", "50")):
            code, out, err = run_cli(capsys, *argv, "--weights", weights)
            assert code == 3 and err.count("\n") == 1 and "refused" in err, (name, argv, err)


def test_the_claim_in_words(certificates):
    """Each verified certificate states its claim: the set, xi(0) = 0 (and alpha(0) = 0), the
    sampling it covers, the profile, and the bounds its proof relies on."""
    etc, paper, stc = certificates["etc"], certificates["etc_paper"], certificates["stc"]
    claim = etc["claim"]
    assert "x0^T P1 x0 <= 1" in claim["statement"] and "alpha(0) = 0" in claim["statement"]
    assert "[vartheta_min, vartheta_max]" in claim["statement"]
    assert claim["initial_state"] == {"xi": 0.0, "alpha": 0.0} and claim["sound"] is True
    assert claim["sampling"]["vartheta_min"] == 1 and claim["sampling"]["vartheta_max"] == 3
    relies = claim["relies_on"]
    assert relies["phi"] == 0.73 and relies["delta_rho"] == 0.3
    assert len(relies["preactivation_intervals"]) == 3  # p_1, p_2, the output
    assert len(relies["rho"]) == len(relies["sigma"]) == 4 + 4 + 1  # hidden + saturation
    assert relies["intersample_steps"] == 3 and relies["iqc"]
    assert paper["claim"]["sound"] is False and "NOT a proof" in paper["claim"]["statement"]
    assert "s_max" in stc["claim"]["statement"] and stc["claim"]["sampling"]["s_max"] == 2
    with jax.enable_x64(True):
        infeasible = certify_event_triggered(pendulum(with_sector=True), _net(), **{
            **ETC, "delta_rho": 5.0})
    assert infeasible.claim == {}



def test_bounds_are_recorded_and_files_without_them_rebuild_with_ibp(certificates):
    assert certificates["etc"]["settings"]["bounds"] == "crown"  # the sound default
    assert certificates["etc_paper"]["settings"]["bounds"] == "ibp"
    with jax.enable_x64(True):
        cert = certify_event_triggered(pendulum(with_sector=True), _net(), bounds="ibp", **ETC)
    old = cert.to_json_dict()
    del old["settings"]["bounds"]  # a file from before bounds were a setting
    report = _check(old)
    assert report.ok, report.failures
    relabelled = _edit(certificates["etc"], ("settings", "bounds"), lambda _: "ibp")
    with jax.enable_x64(True):
        rebuilt = rebuild_problem(Certificate.from_json_dict(relabelled), _net())
    assert rebuilt.settings["bounds"] == "ibp"
