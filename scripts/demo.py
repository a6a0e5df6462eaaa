#!/usr/bin/env python
"""``python scripts/demo.py ARGS`` runs ``sreach-demo ARGS`` (the code is :mod:`sreach_cli.demo`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("demo"))
