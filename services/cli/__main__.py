"""``python -m services.cli``: how launchers start agent processes (a fresh interpreter, never a fork)."""

import sys

from services.cli import main

sys.exit(main())
