"""``python -m cmtouch.train``: ``cmtouch pretrain`` (the form torchrun starts its ranks with)."""

from cmtouch.train.cli import main

raise SystemExit(main())
