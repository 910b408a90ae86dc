"""``python -m jaxverify``: the same as the ``jaxverify`` command."""

import sys

from jaxverify.cli import main

sys.exit(main())
