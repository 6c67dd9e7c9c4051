import sys

from driveworld.cli import main

sys.exit(main())
