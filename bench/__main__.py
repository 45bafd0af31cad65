"""``python -m bench``: the same as the ``bench`` command."""

from .cli import main

main()
