"""``python -m gatetrace``: the same as the ``gatetrace`` command."""

import sys

from gatetrace.cli import main

sys.exit(main())
