"""lerobot_safety: safe robot learning with latent world models, as an extension of Hugging Face LeRobot.

Importing the package registers our gymnasium environments (see :mod:`lerobot_safety.envs`).
"""

import lerobot_safety.envs  # noqa: F401  (gymnasium registration at import)

__version__ = "0.1.0"
