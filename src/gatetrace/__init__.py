"""gatetrace: group-gated priority traces for a multi-objective RL drone controller.

Stages, each importing only the ones before it:
``city`` → ``wind`` → ``env`` → ``policy`` → ``train`` → ``trace`` → ``analysis`` → ``report``.
"""

from gatetrace.errors import GatetraceError
from gatetrace.groups import URBAN_DRONE_GROUPS, GroupSpec, ObservationGroup

__version__ = "0.1.0"

__all__ = ["URBAN_DRONE_GROUPS", "GatetraceError", "GroupSpec", "ObservationGroup", "__version__"]
