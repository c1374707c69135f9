"""cmtouch: touch representations through cross-modal self-supervision.

A reproduction of Zambelli et al., "Learning rich touch representations
through cross-modal self-supervision" (CoRL 2020). Subpackages follow the
data flow: ``sim`` → ``collect`` → ``data`` → ``models``/``objectives`` →
``train`` → ``evaluate`` → ``report``.
"""

import os

# Idle OpenMP threads sleep instead of spinning: beside other busy processes, spinning threads made
# two-thread torch work 6-21x slower on 2 cores, sleeping ones at most 1.3x (docs/under_load.md).
# OpenMP reads this when torch loads, so it holds where cmtouch is imported first; a value the user
# set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def __getattr__(name: str):  # noqa: ANN202 (lazy: `import cmtouch` stays free of torch)
    if name == "load_pretrained":
        from cmtouch.pretrained import load_pretrained

        return load_pretrained
    raise AttributeError(f"module 'cmtouch' has no attribute {name!r}")
