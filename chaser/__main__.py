import sys

from chaser.cli import main

sys.exit(main())
