"""python -m foxhunt"""

import sys

from foxhunt.apps.cli import main

sys.exit(main())
