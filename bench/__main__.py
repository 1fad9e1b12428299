"""`python -m bench [--quick] [--out DIR]`: the same as `nullguard bench` (see bench.cli)."""

import sys

from bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
