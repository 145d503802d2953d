"""`python -m simbench`: the same as the `simbench` command."""

import sys

from simbench.cli import main

sys.exit(main())
