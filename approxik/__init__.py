"""approxik: policy search in joint space and Cartesian space with an approximate inverse kinematics."""
from .dmp import DMP, CartesianDMP
from .ik import ApproximateIK, ExactIK, IKResult
from .policies import SPACES
from .problems import PROBLEMS, Problem, Rollout, make_problem, problem_from_spec
from .robot import IIWA14_URDF, Robot, iiwa14

__all__ = [
    "DMP",
    "IIWA14_URDF",
    "PROBLEMS",
    "SPACES",
    "ApproximateIK",
    "CartesianDMP",
    "ExactIK",
    "IKResult",
    "Problem",
    "Robot",
    "Rollout",
    "iiwa14",
    "make_problem",
    "problem_from_spec",
]
__version__ = "0.1.0"
