"""``python -m taichi_cov.cli``: the ``taichi-cov`` command."""
import sys

from . import main

sys.exit(main())
