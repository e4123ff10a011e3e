"""``python -m stqe`` is the ``stqe`` command."""

from stqe.cli import main

raise SystemExit(main())
