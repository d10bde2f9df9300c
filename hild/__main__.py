"""``python -m hild``: the hild command line."""

import sys

from hild.cli import main

sys.exit(main())
