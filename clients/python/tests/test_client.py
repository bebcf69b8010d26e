"""The Python client against a real server: every route, errors as exceptions with codes,
seq-based retries through a connection that loses an answer, the event stream, tokens, and the
motion model checked against an independent implementation of the book's equations."""

import math
import os
import re
import socket
import ssl
import threading

import pytest

from slamd import Client, Control, Session, Sighting, SlamdError, Step

from conftest import TLS_DIR, TOKENS, Server

ROOT = os.path.join(os.path.dirname(__file__), "..", "..", "..")


def openapi_routes():
    """(method, path) of every operation in api/openapi.yaml, read without a YAML library."""
    text = open(os.path.join(ROOT, "api", "openapi.yaml")).read()
    paths = text[text.index("\npaths:\n"):text.index("\ncomponents:\n")]
    out, current = set(), None
    for line in paths.splitlines():
        m = re.match(r"^  (/\S*):\s*$", line)
        if m:
            current = m.group(1)
            continue
        m = re.match(r"^    (get|post|put|delete|patch):\s*$", line)
        if m and current:
            out.add((m.group(1).upper(), current))
    return out


def test_every_route_of_the_contract_has_a_method():
    routes = openapi_routes()
    assert len(routes) >= 20
    mine = set(Client.ROUTES)
    assert routes - mine == set(), "routes in api/openapi.yaml the client lacks"
    # The document itself is served beside the API, not described in it.
    assert mine - routes == {("GET", "/openapi.yaml")}, "client routes the contract does not have"


def book_velocity(x, y, th, v, w, dt):
    """Thrun et al. Table 5.3 (mean), written independently of slamd's series form."""
    if abs(w) < 1e-12:
        return x + v * dt * math.cos(th), y + v * dt * math.sin(th), th
    r = v / w
    return (x - r * math.sin(th) + r * math.sin(th + w * dt),
            y + r * math.cos(th) - r * math.cos(th + w * dt),
            th + w * dt)


def wrap(a):
    return math.atan2(math.sin(a), math.cos(a))


def test_session_life_and_every_read(server):
    c = Client(server.url)
    assert c.health()["status"] == "ok"
    assert "openapi" in c.openapi()
    s = c.create_session(name="py-rover", motion={"model": "velocity"},
                         sensor={"range_std": 0.1, "bearing_std": 0.02})
    assert s.info.name == "py-rover" and s.info.seq is None
    assert s.info.node is None  # one node: the field is only there with a shared store

    # Prediction only: the mean must follow the book's velocity model exactly.
    x = y = th = 0.0
    for k in range(5):
        v, w, dt = 1.0, 0.2 + 0.05 * k, 0.5
        reply = s.post_control(Control.velocity(v, w, dt))
        x, y, th = book_velocity(x, y, th, v, w, dt)
        assert reply.pose.x == pytest.approx(x, abs=1e-9)
        assert reply.pose.y == pytest.approx(y, abs=1e-9)
        assert wrap(reply.pose.theta - th) == pytest.approx(0.0, abs=1e-9)

    reply = s.post_steps([
        Step(control=Control.velocity(1.0, 0.0, 0.5),
             observations=[Sighting(4.2, 0.3, "tree-1"), Sighting(6.0, -1.1, "tree-2")]),
        Step(control=Control.velocity(1.0, 0.0, 0.5), observations=[Sighting(3.8, 0.36, "tree-1")]),
    ])
    assert [st.status for st in reply.steps] == ["applied", "applied"]
    assert [o.status for o in reply.steps[0].observations] == ["created", "created"]
    assert reply.steps[1].observations[0].status == "updated"
    assert reply.steps[1].observations[0].nis >= 0
    assert reply.seq == 7 and s.last_seq == 7  # 5 controls numbered 1..5, then 6 and 7

    pose = s.pose()
    assert pose.seq == 7 and len(pose.covariance) == 3
    assert pose.covariance[0][1] == pytest.approx(pose.covariance[1][0])
    ros = s.pose_ros()
    cov6 = ros["covariance"]
    assert len(cov6) == 36 and ros["pose"]["position"]["x"] == pytest.approx(pose.x)
    assert cov6[0] == pytest.approx(pose.covariance[0][0])
    assert cov6[35] == pytest.approx(pose.covariance[2][2])

    m = s.map()
    assert set(m.by_id()) == {"tree-1", "tree-2"}
    lm = m.by_id()["tree-1"]
    assert lm.ellipse.semi_major >= lm.ellipse.semi_minor > 0
    # The 95 % ellipse is √(5.991 λ) of the covariance's eigenvalues.
    a, b, d = lm.covariance[0][0], lm.covariance[0][1], lm.covariance[1][1]
    lam = (a + d) / 2 + math.sqrt(((a - d) / 2) ** 2 + b * b)
    assert lm.ellipse.semi_major == pytest.approx(math.sqrt(5.991464547107979 * lam), rel=1e-6)

    cov = s.covariance("robot", "tree-2")
    assert cov.labels == ["robot.x", "robot.y", "robot.theta", "tree-2.x", "tree-2.y"]
    assert cov.matrix[0][0] == pytest.approx(pose.covariance[0][0])

    st = s.state()
    assert len(st.mean) == 3 + 2 * 2 and len(st.covariance) == 7
    assert st.mean[3] == pytest.approx(lm.x)

    traj = s.trajectory()
    # The start pose, then one per step.
    assert len(traj.poses) == 8 and traj.poses[0].seq is None and traj.poses[-1].seq == 7
    assert [p.index for p in s.trajectory(since=traj.poses[2].index).poses] == [
        p.index for p in traj.poses[3:]]
    assert s.stats()["steps_applied"] == 7

    listed = c.sessions()
    assert any(x["id"] == s.id for x in listed.sessions)
    assert c.session(s.id).info.seq == 7

    s.delete()
    with pytest.raises(SlamdError) as e:
        s.pose()
    assert e.value.status == 404 and e.value.code == "session_not_found"


def test_refusals_are_exceptions_with_codes(server):
    c = Client(server.url)
    s = c.create_session()
    with pytest.raises(SlamdError) as e:
        s.post_steps([{"control": {"v": 1, "w": 0, "dt": -0.5}}])
    assert e.value.status == 422 and e.value.code == "negative_dt" and e.value.step == 0
    assert not e.value.retryable
    with pytest.raises(SlamdError) as e:
        c.create_session(motion={"model": "teleport"})
    assert e.value.status in (400, 422) and e.value.code
    assert s.refresh().seq is None  # nothing was applied


def test_a_batch_sent_again_is_never_applied_twice(server):
    c = Client(server.url)
    s = c.create_session()
    steps = [Step(seq=10 + i, control=Control.velocity(1.0, 0.1, 0.1)) for i in range(3)]
    first = s.post_steps(steps)
    again = s.post_steps(steps)
    assert [x.status for x in first.steps] == ["applied"] * 3
    assert [x.status for x in again.steps] == ["duplicate"] * 3
    assert again.pose == first.pose and s.stats()["steps_applied"] == 3
    # Auto-numbered steps continue after the last applied seq.
    nxt = s.post_steps([Step(control=Control.velocity(1.0, 0.1, 0.1))])
    assert nxt.steps[0].seq == 13


class AnswerLosingProxy:
    """A TCP proxy that forwards the first request to slamd, lets slamd apply it, and drops
    the connection before the client sees the answer (a Wi-Fi drop at the worst moment);
    later connections are forwarded whole."""

    def __init__(self, upstream_port):
        self.upstream = upstream_port
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.dropped = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        first = True
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._pipe, args=(client, first), daemon=True).start()
            first = False

    def _pipe(self, client, lose_answer):
        up = socket.create_connection(("127.0.0.1", self.upstream))
        if lose_answer:
            data = b""
            while b"\r\n\r\n" not in data:
                data += client.recv(65536)
            head, _, body = data.partition(b"\r\n\r\n")
            n = int(re.search(rb"(?i)content-length:\s*(\d+)", head).group(1))
            while len(body) < n:
                body += client.recv(65536)
            up.sendall(head + b"\r\n\r\n" + body)
            answer = up.recv(65536)  # slamd answered: the batch was applied
            assert answer.startswith(b"HTTP/1.1 200")
            self.dropped += 1
            client.close()
            up.close()
            return

        def copy(a, b):
            try:
                while True:
                    chunk = a.recv(65536)
                    if not chunk:
                        break
                    b.sendall(chunk)
            except OSError:
                pass
            finally:
                for s in (a, b):
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass

        threading.Thread(target=copy, args=(up, client), daemon=True).start()
        copy(client, up)

    def close(self):
        self.sock.close()


def test_retry_after_a_lost_answer_applies_each_step_once(server):
    direct = Client(server.url)
    info = direct.create_session().info
    proxy = AnswerLosingProxy(server.port)
    try:
        # The handle posts through the proxy: its first batch is applied, its answer lost.
        s = Session(Client(f"http://127.0.0.1:{proxy.port}"), info.id, info)
        reply = s.post_steps([Step(control=Control.velocity(1.0, 0.0, 1.0)) for _ in range(4)],
                             backoff=0.01)
    finally:
        proxy.close()
    assert proxy.dropped == 1
    # The retry carried the same seqs: every step was already applied, none applied twice.
    assert [x.status for x in reply.steps] == ["duplicate"] * 4
    after = direct.session(info.id)
    assert after.info.seq == 4 and after.stats()["steps_applied"] == 4
    assert after.pose().x == pytest.approx(4.0, abs=1e-9)


def test_events_resume_from_an_id(server):
    c = Client(server.url)
    s = c.create_session()
    for k in range(3):
        s.post_observations([Sighting(3.0, 0.1, "post")])
    got = []
    for ev in s.events(last_event_id="1", timeout=10):
        got.append(ev)
        if len(got) == 2:
            break
    assert [e.event for e in got] == ["batch", "batch"]
    assert [e.id for e in got] == ["2", "3"]
    assert got[-1].data["version"] == 3 and got[-1].data["changed"][0]["id"] == "post"


def test_export_import_round_trips(server):
    c = Client(server.url)
    s = c.create_session(name="to-move")
    s.step(Control.velocity(1.0, 0.3, 0.5), [Sighting(2.0, 0.5, "a"), Sighting(3.0, -0.5, "b")])
    doc = s.export()
    t = c.import_session(doc)
    assert t.id != s.id
    assert t.state().covariance == s.state().covariance
    assert t.map().by_id().keys() == s.map().by_id().keys()


def test_interop_files(server):
    c = Client(server.url)
    s = c.create_session(name="files")
    s.step(Control.velocity(1.0, 0.3, 0.5), [Sighting(2.0, 0.5, "a")])
    s.step(Control.velocity(1.0, 0.3, 0.25))
    rows = [line.split() for line in s.trajectory_tum().splitlines() if not line.startswith("#")]
    poses = s.trajectory().poses
    assert [float(r[0]) for r in rows] == [0.0, 0.5, 0.75], "no stamps: the sum of dt"
    assert [(float(r[1]), float(r[2])) for r in rows] == [(p.x, p.y) for p in poses]
    mcap = s.export_mcap()
    assert mcap[:8] == b"\x89MCAP0\r\n" and mcap[-8:] == b"\x89MCAP0\r\n"
    with pytest.raises(SlamdError) as e:
        Session(c, "nope").export_mcap()
    assert e.value.code == "session_not_found"


def test_multi_robot_routes(server):
    c = Client(server.url)
    s = c.create_session(robots=[{"name": "r1"}, {"name": "r2", "initial_pose": {"x": 1, "y": 0, "theta": 0}}])
    r1, r2 = s.robot("r1"), s.robot("r2")
    r1.post_steps([Step(seq=1, stamp=0.5, control=Control.velocity(1.0, 0.0, 0.5),
                        observations=[Sighting(2.0, 0.0, "m")])])
    out = r2.post_steps([Step(seq=1, stamp=0.5, control=Control.velocity(1.0, 0.0, 0.5),
                              observations=[Sighting(1.5, 0.0, "m")])], flush=True)
    assert out.queued == 0
    assert r1.pose()["robot"] == "r1" and r2.pose()["x"] > 1.0
    assert r2.trajectory().poses[-1].seq == 1
    with pytest.raises(SlamdError) as e:
        s.step(Control.velocity(1.0, 0.0, 0.5))
    assert e.value.code == "robot_required"


def test_tokens_roles_and_owners(secured):
    from conftest import TOKENS

    with pytest.raises(SlamdError) as e:
        Client(secured.url).sessions()
    assert e.value.status == 401 and e.value.code == "unauthorized"
    robot = Client(secured.url, token=TOKENS["write"])
    s = robot.create_session(name="lab-rover")
    s.step(Control.velocity(1.0, 0.0, 0.5))
    dash = Client(secured.url, token=TOKENS["read"])
    assert dash.session(s.id).pose().seq == 1
    with pytest.raises(SlamdError) as e:
        dash.session(s.id).step(Control.velocity(1.0, 0.0, 0.5))
    assert e.value.status == 403 and e.value.code == "forbidden"
    with pytest.raises(SlamdError) as e:
        Client(secured.url, token=TOKENS["other"]).session(s.id)
    assert e.value.status == 404 and e.value.code == "session_not_found"
    assert "slamd_" in Client(secured.url, token=TOKENS["admin"]).metrics()


def test_the_pythonrobotics_style_example_maps_the_landmarks(server):
    """``examples/ekf_slam.py`` over five seeds: slamd's path beats dead reckoning by far on
    average and every run maps all eight landmarks to within a metre."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "ekf_slam", os.path.join(os.path.dirname(__file__), "..", "examples", "ekf_slam.py"))
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    runs = [example.run(server.url, seed) for seed in range(5)]
    assert all(r["landmarks"] == 8 for r in runs)
    assert all(r["landmark_rmse"] < 1.0 for r in runs), [r["landmark_rmse"] for r in runs]
    mean_ate = sum(r["ate"] for r in runs) / len(runs)
    mean_dr = sum(r["dead_reckoning_ate"] for r in runs) / len(runs)
    assert mean_ate < 0.5 * mean_dr, (mean_ate, mean_dr)


def test_https_with_a_private_ca_and_a_token():
    """Tokens do not cross Wi-Fi in clear: the server serves TLS (`--tls-cert/--tls-key`),
    the client verifies it against the CA it is given (Python's own ssl, not slamd's code),
    and refuses a server its CA did not sign."""
    s = Server("--durability", "os", tls=True,
               tokens=[{"token": TOKENS["write"], "role": "write", "owner": "lab"}])
    try:
        assert s.url.startswith("https://localhost:")
        c = Client(s.url, token=TOKENS["write"], cafile=os.path.join(TLS_DIR, "ca.pem"))
        session = c.create_session(name="over-tls")
        session.step(Control.velocity(1.0, 0.0, 1.0), seq=1)
        assert abs(session.pose().x - 1.0) < 1e-12
        with pytest.raises(SlamdError) as refused:
            Client(s.url, cafile=os.path.join(TLS_DIR, "ca.pem")).sessions()
        assert refused.value.status == 401

        stranger = Client(s.url, token=TOKENS["write"],
                          cafile=os.path.join(TLS_DIR, "other-ca.pem"), timeout=5)
        with pytest.raises(SlamdError) as untrusted:
            stranger.sessions()
        assert untrusted.value.status == 0 and untrusted.value.code == "transport"
        assert isinstance(untrusted.value.__cause__, ssl.SSLCertVerificationError)
    finally:
        s.stop()
