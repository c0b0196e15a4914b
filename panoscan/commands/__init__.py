"""Subcommands of the ``panoscan`` CLI (see :mod:`panoscan.cli`)."""
