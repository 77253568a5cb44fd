"""`python -m twinloop` is the `twinloop` command (what the container images run)."""

import sys

from twinloop.cli import main

sys.exit(main())
