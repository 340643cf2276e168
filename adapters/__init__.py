"""Device and recording adapters for mlsstream.

This package imports no optional dependency at import time: each adapter
module names the extra it needs and raises
:class:`mlsstream.errors.AdapterUnavailableError` when it is missing.
"""
