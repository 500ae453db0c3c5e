"""`python -m dreamer4 <command>`: the command line of `dreamer4.cli`."""

import sys

from dreamer4.cli import main

sys.exit(main())
