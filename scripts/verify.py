#!/usr/bin/env python
"""``python scripts/verify.py ARGS`` runs ``sreach-verify ARGS`` (the code is :mod:`sreach_cli.verify`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("verify"))
