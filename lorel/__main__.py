import sys

from lorel.cli import main

sys.exit(main())
