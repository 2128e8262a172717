"""``python -m omm_pem``: the same command line as ``omm-pem``."""

from __future__ import annotations

from .cli import main

__all__: list[str] = []

if __name__ == "__main__":
    raise SystemExit(main())
