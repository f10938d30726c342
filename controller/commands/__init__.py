"""One module per `deltacell` subcommand; each defines ``register(subparsers)``.

Shared option helpers live in ``_common.py``.
"""
