"""ammr-hil: the firmware bridge and HIL rig of an autonomous mobile manipulator robot."""

from ammr.errors import AmmrError

__version__ = "0.1.0"
__all__ = ["AmmrError", "__version__"]
