"""``python -m benchmarks [--quick] [--only NAME ...] [--out DIR]``: run the suite."""

import sys

from benchmarks.harness import main

if __name__ == "__main__":
    sys.exit(main(prog="python -m benchmarks"))
