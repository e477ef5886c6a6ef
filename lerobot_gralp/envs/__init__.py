"""LeRobot env configs registered by the plugin (``--env.type=robosuite|adroit|kitchen|pointmaze``).

Each config module must stay light to import (no simulator import at module level): the gym env
classes are imported inside ``create_envs``.
"""

from .adroit import AdroitEnvConfig  # noqa: F401
from .kitchen import KitchenEnvConfig  # noqa: F401
from .pointmaze import PointMazeEnvConfig  # noqa: F401
from .robosuite import RobosuiteEnvConfig  # noqa: F401
