"""cmtouch: touch representations through cross-modal self-supervision.

A reproduction of Zambelli et al., "Learning rich touch representations
through cross-modal self-supervision" (CoRL 2020). Subpackages follow the
data flow: ``sim`` → ``collect`` → ``data`` → ``models``/``objectives`` →
``train`` → ``evaluate`` → ``report``.
"""

__version__ = "0.1.0"


def __getattr__(name: str):  # noqa: ANN202 (lazy: `import cmtouch` stays free of torch)
    if name == "load_pretrained":
        from cmtouch.pretrained import load_pretrained

        return load_pretrained
    raise AttributeError(f"module 'cmtouch' has no attribute {name!r}")
