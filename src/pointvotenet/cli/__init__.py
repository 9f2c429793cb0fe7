"""The ``pointvotenet`` command line: a thin shell over the library, one module per group of
commands (``data``, ``learning``, ``detecting``, ``judging``, ``demo``) on one application
(``app``, with the console entry point ``main``, in ``entry``), with what they share in
``options``.

Heavy imports happen inside the commands so that ``--help`` is instant.
"""
from __future__ import annotations

from pointvotenet.cli.entry import app, main

# Each module registers its commands on the app; --help lists them in this order.
# isort: off
from pointvotenet.cli import data, learning, detecting, judging, demo  # noqa: F401
# isort: on

__all__ = ["app", "main"]
