"""Discovery shim: LeRobot imports installed distributions named ``lerobot_policy_*`` by that exact name.

Importing it imports :mod:`lerobot_gralp`, which registers ``--policy.type=gralp`` and the
``robosuite`` / ``adroit`` / ``kitchen`` env types with LeRobot's config registries.
"""

import lerobot_gralp  # noqa: F401  (import side effects: config registration)
