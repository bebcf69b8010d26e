"""EKF-SLAM against slamd, in the style of the PythonRobotics EKF-SLAM demo.

A robot drives a circle among eight landmarks with noisy velocity odometry and a range-bearing
sensor (names known, as in PythonRobotics); every step is posted to slamd, and the live
estimate, its landmark ellipses, the dead-reckoning path and the truth are plotted.

    python examples/ekf_slam.py --url http://127.0.0.1:8080 --png ekf_slam.png

Without ``--png`` nothing is drawn (no matplotlib needed): the script prints the errors.
"""

from __future__ import annotations

import argparse
import math
import random
from typing import Dict, List, Tuple

from slamd import Client, Control, Sighting, Step

DT = 0.1  # [s]
SIM_TIME = 50.0  # [s]
MAX_RANGE = 20.0  # [m]
V, W = 1.0, 0.1  # the circle's commanded velocities [m/s], [rad/s]
# The true noise of the simulated robot and sensor (what the session is told, too).
Q_V, Q_W = 0.1, math.radians(5.0)  # odometry std [m/s], [rad/s]
R_RANGE, R_BEARING = 0.2, math.radians(1.0)  # sensor std [m], [rad]
LANDMARKS = [(10.0, -2.0), (15.0, 10.0), (3.0, 15.0), (-5.0, 20.0),
             (-5.0, 5.0), (0.0, 25.0), (8.0, 22.0), (12.0, 5.0)]


def motion(x: float, y: float, th: float, v: float, w: float, dt: float) -> Tuple[float, float, float]:
    if abs(w) < 1e-9:
        return x + v * dt * math.cos(th), y + v * dt * math.sin(th), th
    r = v / w
    return (x - r * math.sin(th) + r * math.sin(th + w * dt),
            y + r * math.cos(th) - r * math.cos(th + w * dt), th + w * dt)


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def run(url: str, seed: int = 0, token: str | None = None) -> Dict[str, object]:
    rng = random.Random(seed)
    client = Client(url, token=token)
    # alphas: odometry noise variances as the velocity model's (v², w²) terms would give the
    # std above at the commanded speeds; pose_noise none.
    session = client.create_session(
        name=f"python-ekf-slam-{seed}",
        motion={"model": "velocity",
                "alphas": [(Q_V / V) ** 2, 0.0, 0.0, (Q_W / W) ** 2]},
        sensor={"range_std": R_RANGE, "bearing_std": R_BEARING, "max_range": MAX_RANGE,
                "fov": 2 * math.pi},
    )
    truth, dead, est = [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0)]
    batch: List[Step] = []
    t = 0.0
    while t < SIM_TIME:
        t += DT
        truth.append(motion(*truth[-1], V, W, DT))
        # Odometry: the commanded velocities, corrupted.
        v, w = V + rng.gauss(0, Q_V), W + rng.gauss(0, Q_W)
        dead.append(motion(*dead[-1], v, w, DT))
        x, y, th = truth[-1]
        seen = []
        for i, (lx, ly) in enumerate(LANDMARKS):
            d = math.hypot(lx - x, ly - y)
            if d <= MAX_RANGE:
                seen.append(Sighting(range=d + rng.gauss(0, R_RANGE),
                                     bearing=wrap(math.atan2(ly - y, lx - x) - th + rng.gauss(0, R_BEARING)),
                                     landmark=f"L{i}"))
        batch.append(Step(control=Control.velocity(v, w, DT), observations=seen, stamp=round(t, 6)))
        if len(batch) == 10:  # a batch per second, as a robot on a slow link would post
            reply = session.post_steps(batch)
            est.extend((s.pose.x, s.pose.y, s.pose.theta) for s in reply.steps)
            batch = []
    if batch:
        reply = session.post_steps(batch)
        est.extend((s.pose.x, s.pose.y, s.pose.theta) for s in reply.steps)
    m = session.map()
    errs = [math.hypot(lm.x - LANDMARKS[int(lm.id[1:])][0], lm.y - LANDMARKS[int(lm.id[1:])][1])
            for lm in m.landmarks]
    ate = math.sqrt(sum((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 for a, b in zip(est, truth)) / len(truth))
    dr = math.sqrt(sum((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 for a, b in zip(dead, truth)) / len(truth))
    return {"session": session, "map": m, "truth": truth, "dead": dead, "est": est,
            "landmark_rmse": math.sqrt(sum(e * e for e in errs) / len(errs)),
            "ate": ate, "dead_reckoning_ate": dr, "landmarks": len(m.landmarks)}


def plot(result: Dict[str, object], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(*zip(*[(p[0], p[1]) for p in result["truth"]]), "-b", label="truth")
    ax.plot(*zip(*[(p[0], p[1]) for p in result["dead"]]), "-k", label="dead reckoning")
    ax.plot(*zip(*[(p[0], p[1]) for p in result["est"]]), "-r", label="slamd EKF-SLAM")
    ax.plot(*zip(*LANDMARKS), "*k", markersize=10, label="true landmarks")
    for lm in result["map"].landmarks:
        e = lm.ellipse
        ax.add_patch(Ellipse((lm.x, lm.y), 2 * e.semi_major, 2 * e.semi_minor,
                             angle=math.degrees(e.angle), fill=False, color="g"))
        ax.plot(lm.x, lm.y, "xg")
    ax.set_aspect("equal")
    ax.grid(True)
    ax.legend(loc="lower left")
    ax.set_title(f"slamd from Python: ATE {result['ate']:.2f} m "
                 f"(dead reckoning {result['dead_reckoning_ate']:.2f} m), "
                 f"landmarks {result['landmark_rmse']:.2f} m")
    fig.savefig(path, dpi=90, bbox_inches="tight")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--token")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--png", help="write the plot here (needs matplotlib)")
    args = ap.parse_args()
    r = run(args.url, args.seed, args.token)
    print(f"session {r['session'].id}: {r['landmarks']} landmarks, ATE {r['ate']:.3f} m "
          f"(dead reckoning {r['dead_reckoning_ate']:.3f} m), landmark RMSE {r['landmark_rmse']:.3f} m")
    if args.png:
        plot(r, args.png)
        print(f"plot: {args.png}")


if __name__ == "__main__":
    main()
