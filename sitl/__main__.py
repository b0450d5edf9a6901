"""``python -m sitl ...`` = ``formation sitl ...``."""

import sys

from tools.sitl_cmd import main

sys.exit(main())
