"""Typed requests and replies. Replies keep the decoded JSON in ``raw`` so fields a newer server
adds are never lost; requests serialize to exactly the wire format of ``api/openapi.yaml``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional


def _opt(d: Dict[str, Any], k: str) -> Any:
    return d.get(k)


# ---- requests -------------------------------------------------------------------------------


@dataclass
class Control:
    """A control in the session's motion model; build one with :meth:`velocity`,
    :meth:`odometry` or :meth:`ackermann`."""

    fields: Dict[str, Any]

    @staticmethod
    def velocity(v: float, w: float, dt: float) -> "Control":
        """Velocity model: translational ``v`` [m/s], rotational ``w`` [rad/s] for ``dt`` [s]."""
        return Control({"v": v, "w": w, "dt": dt})

    @staticmethod
    def odometry(rot1: float, trans: float, rot2: float, dt: float) -> "Control":
        """Odometry model: rotate, translate, rotate (Thrun et al. Table 5.6)."""
        return Control({"rot1": rot1, "trans": trans, "rot2": rot2, "dt": dt})

    @staticmethod
    def odometry_poses(frm: "Pose", to: "Pose", dt: float) -> "Control":
        """Odometry model from two successive odometry poses."""
        return Control({"from": frm.to_json(), "to": to.to_json(), "dt": dt})

    @staticmethod
    def ackermann(speed: float, steer: float, dt: float) -> "Control":
        """Ackermann model: encoder ``speed`` [m/s] and ``steer`` angle [rad]."""
        return Control({"speed": speed, "steer": steer, "dt": dt})

    def to_json(self) -> Dict[str, Any]:
        return dict(self.fields)


@dataclass
class Sighting:
    """A range-bearing sighting in the sensor frame. ``landmark`` names it in ``known`` mode;
    ``robot`` names another robot seen (multi-robot sessions)."""

    range: float
    bearing: float
    landmark: Optional[str] = None
    signature: Optional[float] = None
    robot: Optional[str] = None

    def to_json(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"range": self.range, "bearing": self.bearing}
        for k in ("landmark", "signature", "robot"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out


@dataclass
class Step:
    """One step: predict with ``control`` (if any), then apply ``observations``. ``seq`` makes
    retries safe; :meth:`Session.post_steps` fills it in when it is ``None``."""

    control: Optional[Control] = None
    observations: List[Sighting] = field(default_factory=list)
    seq: Optional[int] = None
    stamp: Optional[float] = None

    def to_json(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {}
        if self.seq is not None:
            out["seq"] = self.seq
        if self.stamp is not None:
            out["stamp"] = self.stamp
        if self.control is not None:
            out["control"] = self.control.to_json()
        if self.observations:
            out["observations"] = [o.to_json() for o in self.observations]
        return out


# ---- replies --------------------------------------------------------------------------------


@dataclass
class Pose:
    """A planar pose [m, m, rad]."""

    x: float
    y: float
    theta: float

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Pose":
        return Pose(d["x"], d["y"], d["theta"])

    def to_json(self) -> Dict[str, Any]:
        return {"x": self.x, "y": self.y, "theta": self.theta}


@dataclass
class Ellipse:
    """A 95 % confidence ellipse: semi-axes [m] and the major axis' angle [rad]."""

    confidence: float
    semi_major: float
    semi_minor: float
    angle: float

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Ellipse":
        return Ellipse(d["confidence"], d["semi_major"], d["semi_minor"], d["angle"])


@dataclass
class PoseEstimate:
    """``GET /pose``: the pose, its 3×3 covariance over (x, y, θ) and where it stands."""

    x: float
    y: float
    theta: float
    covariance: List[List[float]]
    version: int
    seq: Optional[int]
    stamp: Optional[float]
    raw: Dict[str, Any]

    @property
    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "PoseEstimate":
        return PoseEstimate(
            d["x"], d["y"], d["theta"], d["covariance"], d["version"], d.get("seq"),
            d.get("stamp"), d,
        )


@dataclass
class Landmark:
    """A landmark of the map, with its 2×2 covariance and 95 % ellipse."""

    id: str
    x: float
    y: float
    covariance: List[List[float]]
    status: str
    observations: int
    ellipse: Ellipse

    @property
    def confirmed(self) -> bool:
        return self.status == "confirmed"

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Landmark":
        return Landmark(
            d["id"], d["x"], d["y"], d["covariance"], d["status"], d["observations"],
            Ellipse.from_json(d["ellipse"]),
        )


@dataclass
class Map:
    """``GET /map``: every landmark, and the robots of a multi-robot session."""

    version: int
    seq: Optional[int]
    landmarks: List[Landmark]
    robots: List[Dict[str, Any]]
    raw: Dict[str, Any]

    def by_id(self) -> Dict[str, Landmark]:
        return {lm.id: lm for lm in self.landmarks}

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Map":
        return Map(
            d["version"], d.get("seq"), [Landmark.from_json(x) for x in d["landmarks"]],
            d.get("robots") or [], d,
        )


@dataclass
class SightingResult:
    """What became of one sighting: ``updated``, ``created``, ``provisional``, ``rejected``
    (with ``reason``) or any status a newer server adds (e.g. ``ambiguous``)."""

    status: str
    landmark: Optional[str]
    nis: Optional[float]
    reason: Optional[str]
    robot: Optional[str]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "SightingResult":
        return SightingResult(
            d["status"], d.get("landmark"), d.get("nis"), d.get("reason"), d.get("robot")
        )


@dataclass
class StepResult:
    """One step's answer: ``applied``, ``duplicate`` (its seq was applied before) or
    ``queued`` (multi-robot reorder window)."""

    status: str
    seq: Optional[int]
    pose: Optional[Pose]
    observations: List[SightingResult]
    pruned: List[str]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "StepResult":
        pose = d.get("pose")
        return StepResult(
            d["status"], d.get("seq"), Pose.from_json(pose) if pose else None,
            [SightingResult.from_json(o) for o in d.get("observations", [])],
            d.get("pruned") or [],
        )


@dataclass
class StepsReply:
    """A batch's answer: the session's version and pose after it, one result per step."""

    version: int
    seq: Optional[int]
    pose: Pose
    steps: List[StepResult]
    queued: Optional[int]
    raw: Dict[str, Any]

    @property
    def applied(self) -> int:
        return sum(1 for s in self.steps if s.status == "applied")

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "StepsReply":
        return StepsReply(
            d["version"], d.get("seq"), Pose.from_json(d["pose"]),
            [StepResult.from_json(s) for s in d["steps"]], d.get("queued"), d,
        )


@dataclass
class Covariance:
    """``GET /covariance``: a joint block with one label per row."""

    version: int
    of: List[str]
    labels: List[str]
    matrix: List[List[float]]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Covariance":
        return Covariance(d["version"], d["of"], d["labels"], d["matrix"])


@dataclass
class State:
    """``GET /state``: the full mean and covariance, with one label per component."""

    version: int
    seq: Optional[int]
    labels: List[str]
    mean: List[float]
    covariance: List[List[float]]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "State":
        return State(d["version"], d.get("seq"), d["labels"], d["mean"], d["covariance"])


@dataclass
class TrajectoryPoint:
    """One kept pose, numbered by ``index`` (page with ``since``)."""

    index: int
    x: float
    y: float
    theta: float
    seq: Optional[int]
    stamp: Optional[float]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "TrajectoryPoint":
        return TrajectoryPoint(
            d["index"], d["x"], d["y"], d["theta"], d.get("seq"), d.get("stamp")
        )


@dataclass
class Trajectory:
    version: int
    poses: List[TrajectoryPoint]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "Trajectory":
        return Trajectory(d["version"], [TrajectoryPoint.from_json(p) for p in d["poses"]])


@dataclass
class SessionInfo:
    """A session's settings as resolved (every default filled in), version, seq and stats."""

    id: str
    name: Optional[str]
    created_at: float
    version: int
    seq: Optional[int]
    config: Dict[str, Any]
    stats: Dict[str, Any]
    #: With several nodes over PostgreSQL, the node holding the session (``{"id", "url"}``,
    #: where its Foxglove endpoint is); ``None`` on one node.
    node: Optional[Dict[str, Any]] = None

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "SessionInfo":
        return SessionInfo(
            d["id"], d.get("name"), d["created_at"], d["version"], d.get("seq"), d["config"],
            d["stats"], d.get("node"),
        )


@dataclass
class SessionList:
    """``GET /v1/sessions``: the caller's sessions, and stored sessions that failed to recover."""

    count: int
    sessions: List[Dict[str, Any]]
    failed: List[Dict[str, Any]]

    @staticmethod
    def from_json(d: Dict[str, Any]) -> "SessionList":
        return SessionList(d["count"], d["sessions"], d.get("failed") or [])


@dataclass
class Event:
    """One Server-Sent Event: ``event`` (``batch``, …), ``id`` (resume with it) and the
    decoded ``data``."""

    event: str
    id: Optional[str]
    data: Any
