"""``python -m app.cli``: the ``dempc`` command."""

from app.cli import main

main()
