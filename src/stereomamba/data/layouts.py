"""Named on-disk dataset layouts (registered into :func:`stereomamba.data.build_dataset`)."""

from __future__ import annotations
