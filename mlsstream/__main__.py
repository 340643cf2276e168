"""``python -m mlsstream`` is the same as the ``mlsstream`` command."""

import sys

from mlsstream.cli import main

sys.exit(main())
