"""``python -m lfplatform``: the ``lfplatform`` command."""

from lfplatform.cli import main

main()
