#!/usr/bin/env python
"""``python scripts/evaluate.py ARGS`` runs ``sreach-evaluate ARGS`` (the code is :mod:`sreach_cli.evaluate`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("evaluate"))
