"""``python -m cbr.cli``: the ``cbr`` command."""

from cbr.cli import main

raise SystemExit(main())
