"""``python -m polysense.cli``: the ``polysense`` command."""

from polysense.cli.main import main

raise SystemExit(main())
