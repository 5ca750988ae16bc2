"""``python -m spider_hil`` is the ``spider-hil`` command."""

import sys

from spider_hil.cli import main

sys.exit(main())
