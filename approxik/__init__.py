"""approxik: policy search in joint space and Cartesian space with an approximate inverse kinematics."""
from .ik import ApproximateIK, ExactIK, IKResult
from .robot import IIWA14_URDF, Robot, iiwa14

__all__ = ["ApproximateIK", "ExactIK", "IIWA14_URDF", "IKResult", "Robot", "iiwa14"]
__version__ = "0.1.0"
