"""``python -m calib.docgen``: write the generated reference pages (``--check``: only check)."""

import sys

from calib.docgen import main

sys.exit(main())
