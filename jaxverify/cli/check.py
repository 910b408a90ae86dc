"""``jaxverify check``: re-check a certificate file before believing it
(:func:`jaxverify.certificates.check_certificate`).

Rebuilds the problem from the file's settings and the network (``--weights``, default the
recorded path), evaluates every LMI at the recorded variables in float64, recomputes the
derived fields and compares the network's SHA-256 with the recorded one. Prints ``check:
passed`` or ``check FAILED: <first failure>`` and every failed item; exit code 0 or 1.
"""

from __future__ import annotations

import json
from pathlib import Path

from jaxverify.cli._common import CLIError, load_network

EXIT_FAILED = 1


def add_parser(sub) -> None:
    p = sub.add_parser(
        "check", help="re-check a certificate file (every LMI in float64, derived fields, network)",
        description="Rebuild a certificate's problem from its recorded settings and network, "
                    "re-evaluate every LMI and sign constraint at the recorded variables in "
                    "float64, recompute the derived fields (P1, ellipsoid, area, margins, "
                    "sound) and compare the network's SHA-256 with the recorded one.",
        epilog="exit codes: 0 the certificate passed, 1 it failed the check, 2 usage error")
    p.add_argument("certificate", metavar="CERT.json", help="certificate from jaxverify certify")
    p.add_argument("--weights", default=None,
                   help="the network the certificate is claimed for (default: its recorded path)")
    p.set_defaults(handler=run)


def read_document(path: str, flag: str) -> dict:
    """The JSON object in ``path``."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CLIError(flag, f"cannot read {path} as JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise CLIError(flag, f"expected a JSON object in {path}, got {type(doc).__name__}")
    return doc


def checked_certificate(path: str, weights: str | None, flag: str = "--certificate"):
    """``(certificate, network, check report)`` of the certificate file ``path``."""
    import jax

    from jaxverify.certificates import Certificate, check_certificate
    from jaxverify.errors import JaxVerifyError

    doc = read_document(path, flag)
    with jax.enable_x64(True):
        try:
            cert = Certificate.from_json_dict(doc)
        except JaxVerifyError as exc:
            raise CLIError(flag, str(exc)) from None
        net, _ = load_network(weights or cert.settings.get("weights"), cert.settings.get("u_max"))
        return cert, net, check_certificate(cert, net, doc=doc)


def run(args) -> int:
    _, _, report = checked_certificate(args.certificate, args.weights, "CERT.json")
    if report.ok:
        print(f"check: passed ({len(report.lmi_max_eig)} LMIs re-evaluated in float64, "
              f"{report.seconds:.2f} s)")
        return 0
    print(f"check FAILED: {report.first_failure}")
    for item in report.failures[1:]:
        print(f"  also: {item}")
    return EXIT_FAILED
