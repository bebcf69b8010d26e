"""slamd: a Python client for the networked EKF-SLAM service.

>>> from slamd import Client, Control, Sighting, Step
>>> session = Client("http://127.0.0.1:8080").create_session(name="rover-1")
>>> session.step(Control.velocity(1.0, 0.1, 0.5), [Sighting(4.2, 0.3, "tree-1")]).pose
"""

from .client import Client, Robot, Session
from .errors import SlamdError
from .models import (
    Control,
    Covariance,
    Ellipse,
    Event,
    Landmark,
    Map,
    Pose,
    PoseEstimate,
    SessionInfo,
    SessionList,
    Sighting,
    SightingResult,
    State,
    Step,
    StepResult,
    StepsReply,
    Trajectory,
    TrajectoryPoint,
)

__all__ = [
    "Client", "Robot", "Session", "SlamdError", "Control", "Covariance", "Ellipse", "Event",
    "Landmark", "Map", "Pose", "PoseEstimate", "SessionInfo", "SessionList", "Sighting",
    "SightingResult", "State", "Step", "StepResult", "StepsReply", "Trajectory",
    "TrajectoryPoint",
]
__version__ = "0.1.0"
