#!/usr/bin/env python
"""``python scripts/target_capture.py ARGS`` runs ``python -m sreach_cli.target_capture ARGS`` (the code is :mod:`sreach_cli.target_capture`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("target_capture"))
