# SPDX-License-Identifier: BSD-3-Clause
"""``python -m impact_qp.bag BAG``: the same as ``impact_qp bag-recover BAG``."""

import sys

from impact_qp.bag.recover import main

if __name__ == '__main__':
    sys.exit(main())
