"""Train a driver for one cell, from scratch: ``python train.py --tyre 4 --layout awd`` (``--help`` for more).

The command line lives in :mod:`agents.cli`; the pipeline it runs in :mod:`agents.pipeline`.
"""

import sys

from agents.cli import main

if __name__ == "__main__":
    sys.exit(main())
