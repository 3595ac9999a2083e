"""The MuJoCo robot loop (paper sec. 4.4): scene, kinematics, Algorithm 2, episodes.

Importing this package does not import MuJoCo; the submodules ``scene``, ``kinematics``,
``controller``, ``episodes`` and ``viewer`` do (``evaluation`` and ``preflight`` import them
on use; ``errors``, the robot stack's user-facing errors, never does).
"""

from torchmosaic.robot.config import RobotConfig, robot_config_from_dict

__all__ = ["RobotConfig", "robot_config_from_dict"]
