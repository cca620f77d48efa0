"""``python -m stereomamba`` (used by ``torchrun -m stereomamba train ...``)."""

from stereomamba.cli.main import main

raise SystemExit(main())
