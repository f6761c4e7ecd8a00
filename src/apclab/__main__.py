import sys

from apclab.cli import main

sys.exit(main())
