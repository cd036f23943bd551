"""Sub-commands of the ``daisyd`` CLI, one module each (see :mod:`daisyd.cli`)."""
