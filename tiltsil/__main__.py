"""``python -m tiltsil`` is the ``tiltsil`` command."""

import sys

from tiltsil.app.cli import main

sys.exit(main())
