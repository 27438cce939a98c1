# SPDX-License-Identifier: BSD-3-Clause
"""``python -m impact_qp.plot BAG --out DIR``: the same as ``impact_qp plot BAG --out DIR``."""

import sys

from impact_qp.plot.figures import main

if __name__ == '__main__':
    sys.exit(main())
