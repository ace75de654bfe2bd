"""``python -m casa_plugin.cli`` = the ``casa`` command (used by subprocess-based runners)."""

import sys

from casa_plugin.cli import main

sys.exit(main())
