"""``python -m service.cli``: the ``den3d`` command."""

import sys

from service.cli import main

sys.exit(main())
