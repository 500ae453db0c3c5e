import sys

from dreamer4.cli import main

sys.exit(main())
