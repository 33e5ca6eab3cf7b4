"""``python -m qftjax``: the same entry point as the ``qftjax`` console script."""
import sys

from experiments.cli import main

sys.exit(main())
