"""The ``physreg`` command: a thin loader of sub-commands registered by the packages as plug-ins."""
