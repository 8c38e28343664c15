"""Sub-commands of the ``handmvnet`` CLI, one module each (see :mod:`handmvnet.cli`)."""
