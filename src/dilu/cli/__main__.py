"""``python -m dilu.cli``."""

import sys

from dilu.cli import main

sys.exit(main())
