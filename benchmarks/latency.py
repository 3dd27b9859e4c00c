"""Batch-1 latency of every policy and preset, plus ProDMP decoding alone (issue 2).

    python benchmarks/latency.py [--obs-dim 16] [--action-dim 4] [--calls 200] [--device cpu] [--json FILE]

Runs `mpdiff latency --policy all --preset all` with the same options and prints its table; the machine is
named on top of the table. Latency is the median (and p95) of at least 200 calls after 20 warm-up calls.
"""

import sys

from mpdiff.cli import main

if __name__ == "__main__":
    sys.exit(main(["latency", "--policy", "all", "--preset", "all", *sys.argv[1:]]))
