"""``python -m jaxmpc`` runs the command line."""

import sys

from jaxmpc._cli import main

sys.exit(main())
