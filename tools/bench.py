#!/usr/bin/env python
"""Side-by-side benchmark of e2h_torch stages against their peers: ``e2h-torch bench`` from a checkout.

See :mod:`e2h_torch.bench` (``python tools/bench.py --help``).
"""
import sys

from e2h_torch.bench import main

if __name__ == "__main__":
    sys.exit(main())
