"""``python -m cmtouch.pipeline``: see :func:`cmtouch.pipeline.main`."""

import sys

from cmtouch.pipeline import main

sys.exit(main())
