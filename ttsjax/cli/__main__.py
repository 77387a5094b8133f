"""`python -m ttsjax.cli`."""

import sys

from ttsjax.cli.app import main

sys.exit(main())
