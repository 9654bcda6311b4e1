"""Standalone entry point: ``python -m rff_core.collect --suite S --profile P --out DIR``."""

from __future__ import annotations

import sys

from rff_core.collect.cli import main

if __name__ == "__main__":
    sys.exit(main())
