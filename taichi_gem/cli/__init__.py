"""The ``taichi-gem`` command: the parser in :mod:`taichi_gem.cli.main`, one module per
subcommand."""
