"""``python -m taichi_gem.cli``: the ``taichi-gem`` command."""

import sys

from taichi_gem.cli.main import main

sys.exit(main())
