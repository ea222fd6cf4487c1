"""Kinematics of the AMMR (paper secs 3.1-3.4), pure numpy, no I/O, no clocks.

- :mod:`.planar`: ``Pose2D``, ``Twist2D``, the SE(2) exponential, body <-> world velocity (eqs 4-5).
- :mod:`.mecanum`: ``MecanumKinematics`` (eqs 1-3, eq 3 corrected) with the slip residual.
- :mod:`.odometry`: ``WheelOdometry`` from wrapping encoder counters (exact / midpoint / Euler).
- :mod:`.arm`: ``ArmKinematics``: DH FK (eqs 6-8, eq 7 corrected), analytic IK with every solution,
  Jacobian, manipulability, joint-limit representations, batched FK/IK.
- :mod:`.selection`: ``IKStream``: solution selection for command streams (eqs 10-11 corrected)
  with a branch-flip guard.

Derivations and the paper's errata: ``docs/kinematics.md``.
"""

from ammr.kinematics.arm import (IK_TOLERANCES, ArmKinematics, DHParams, IKBatch, IKFlag, IKResult,
                                              IKSolution, IKTolerances, dh_matrix, nearest_representation,
                                              representations, wrap_to_pi)
from ammr.kinematics.mecanum import MecanumKinematics, WheelFit
from ammr.kinematics.odometry import OdometryFlag, OdometryState, WheelOdometry, counter_delta
from ammr.kinematics.planar import (INTEGRATION_METHODS, IntegrationMethod, Pose2D, Twist2D,
                                                 integrate_twist, se2_exp, se2_log, step_pose, twist_body_to_world,
                                                 twist_world_to_body, wrap_angle)
from ammr.kinematics.selection import IKStream, SelectFlag, SelectionResult

__all__ = [
    "Pose2D", "Twist2D", "IntegrationMethod", "INTEGRATION_METHODS", "wrap_angle", "se2_exp", "se2_log",
    "integrate_twist", "step_pose", "twist_body_to_world", "twist_world_to_body",
    "MecanumKinematics", "WheelFit",
    "WheelOdometry", "OdometryState", "OdometryFlag", "counter_delta",
    "ArmKinematics", "DHParams", "IKFlag", "IKSolution", "IKResult", "IKBatch", "IKTolerances", "IK_TOLERANCES",
    "dh_matrix", "representations", "nearest_representation", "wrap_to_pi",
    "IKStream", "SelectionResult", "SelectFlag",
]
