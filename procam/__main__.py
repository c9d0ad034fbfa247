"""``python -m procam``: the same as the ``procam`` command."""
import sys

from procam.cli import main

sys.exit(main())
