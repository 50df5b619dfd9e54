"""``python -m trajrobust.cli ARGS``: the ``bench`` command without its console script."""

import sys

from trajrobust.cli import main

sys.exit(main())
