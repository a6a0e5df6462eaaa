#!/usr/bin/env python
"""``python scripts/benchmark.py ARGS`` runs ``sreach-benchmark ARGS`` (the code is :mod:`sreach_cli.benchmark`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("benchmark"))
