"""``python -m jaxverify``: the same as the ``jaxverify`` command."""

from jaxverify.cli import entry

entry()
