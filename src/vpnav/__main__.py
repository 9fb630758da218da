"""`python -m vpnav` runs the command line."""

import sys

from vpnav.cli import main

sys.exit(main())
