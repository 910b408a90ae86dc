"""The ``jaxverify`` command line: ``simulate``, ``certify``, ``validate``, ``check``, ``train``,
``reproduce`` (one module each).

``jaxverify simulate`` runs the paper's pendulum loop under periodic, event-triggered or
self-triggered sampling, prints the transmission counts, and writes JSON and a figure.
``jaxverify certify`` solves the certificate SDP (one point, a grid, or a search over
delta_rho), prints a table and writes the certificates as JSON and the ellipses as a figure.
``jaxverify validate`` tests a certificate by simulation; ``jaxverify check`` re-checks a
certificate file; ``jaxverify train`` runs expert, imitation and certified training;
``jaxverify reproduce`` runs the paper's Section 5 and writes a Markdown report. Bad input gets one line naming the
flag and what was expected, and exit code 2. The subcommands import the library lazily, so
that ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
from pathlib import Path

from jaxverify.cli import certify, check, reproduce, simulate, train, validate
from jaxverify.cli._common import (
    EXIT_REFUSED, EXIT_USAGE, CertificateRefused, CLIError, apply_config,
)
from jaxverify.errors import JaxVerifyError

__all__ = ["CACHE_ENV", "EXIT_USAGE", "CLIError", "build_parser", "entry", "main"]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxverify")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxverify",
        description="Verify neural-network feedback controllers with aperiodic sampling.",
    )
    parser.add_argument("--version", action="version", version=f"jaxverify {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (simulate, certify, validate, check, train, reproduce):
        command.add_parser(sub)
    return parser


CACHE_ENV = "JAXVERIFY_CACHE_DIR"


"""Where the CLI keeps JAX's persistent compilation cache ("off" disables it)."""


def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache for the CLI process (not the library): the compiled
    LMI linearisations then survive between runs (a certify run's build drops from about 6 s
    to about 2.6 s on the paper's network)."""
    where = os.environ.get(CACHE_ENV, str(Path.home() / ".cache" / "jaxverify" / "xla"))
    if where.strip().lower() in ("", "off", "none", "0"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _apply_config(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """``COMMAND --config FILE``: the file's settings become that command's defaults (flags
    override them; a required flag may come from the file), for the commands that take one."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    command = sub.choices.get(argv[0]) if argv else None
    if command is None or command.get_default("config_parser") is None:
        return
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv[1:])
    if known.config:
        apply_config(command, known.config)


def entry() -> None:
    """The ``jaxverify`` command: :func:`main`, then the process ends without the interpreter's
    teardown where nothing is left to tear down (no Ray, no thread but this one).

    That teardown (JAX's ``clean_up`` and the collection of every module's objects) took
    0.8-1.2 s after a one-shot ``certify`` on the 2-core machine, longer than the float64 check.
    Every output is written and closed before :func:`main` returns; here stdout, stderr and
    the logging handlers are flushed before ``os._exit``. An exception leaves as usual.
    """
    code = main()
    if "ray" in sys.modules or threading.active_count() > 1:
        sys.exit(code)  # their exit handlers stop processes and threads
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        _apply_config(parser, argv)
    except CLIError as exc:
        print(f"jaxverify {argv[0]}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    args = parser.parse_args(argv)
    vars(args).pop("config_parser", None)
    _enable_compilation_cache()
    try:
        return args.handler(args)
    except CLIError as exc:
        print(f"jaxverify {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CertificateRefused as exc:
        print(f"jaxverify {args.command}: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except JaxVerifyError as exc:
        print(f"jaxverify {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE

