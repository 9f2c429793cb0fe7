"""``python -m pointvotenet.cli``: the same as the ``pointvotenet`` command."""
from pointvotenet.cli import main

main()
