"""``python -m panoscan``."""

import sys

from panoscan.cli import main

sys.exit(main())
