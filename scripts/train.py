#!/usr/bin/env python
"""``python scripts/train.py ARGS`` runs ``sreach-train ARGS`` (the code is :mod:`sreach_cli.train`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("train"))
