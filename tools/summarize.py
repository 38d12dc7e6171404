"""Summarise a run's results.h5 (kept for old habits): the same as ``tdem summarize RUN_DIR [--at 5,15,20,40]``.

    python tools/summarize.py RUN_DIR [--at 5,15,20,40]
"""

from __future__ import annotations

import sys

from tdem.cli import main

if __name__ == "__main__":
    sys.exit(main(["summarize", *sys.argv[1:]]))
