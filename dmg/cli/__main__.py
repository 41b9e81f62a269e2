"""``python -m dmg.cli``: the ``dmg`` command."""

import sys

from dmg.cli import main

sys.exit(main())
