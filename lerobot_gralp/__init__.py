"""lerobot-gralp: GRALP as a LeRobot policy plugin.

Importing this package registers ``GralpConfig`` (``--policy.type=gralp``) and the env configs
(``--env.type=robosuite|adroit|kitchen``) with LeRobot's draccus registries. LeRobot's plugin discovery
imports it through the ``lerobot_policy_gralp`` distribution; nothing else is needed.
"""

from . import envs  # noqa: F401  (registers env configs)
from .configuration_gralp import GralpConfig

__all__ = ["GralpConfig"]
