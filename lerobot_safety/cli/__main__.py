"""``python -m lerobot_safety.cli ...`` is ``lerobot-safety ...``."""

import sys

from lerobot_safety.cli import main

sys.exit(main())
