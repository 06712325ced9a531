"""``python -m recede.server.tools.cli``: the ``recede`` command."""

import sys

from recede.server.tools.cli import main

sys.exit(main())
