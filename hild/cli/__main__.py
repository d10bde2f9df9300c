"""``python -m hild.cli``."""

import sys

from hild.cli import main

sys.exit(main())
