"""`python -m apclab`: the command line, and the entry point torchrun starts on every rank
(`torchrun --nproc-per-node N -m apclab train ...`)."""

import sys

from apclab.cli import main

if __name__ == "__main__":
    sys.exit(main())
