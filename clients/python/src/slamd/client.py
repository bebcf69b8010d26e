"""The HTTP client: one persistent connection per :class:`Client` (use one client per thread),
JSON in and out, problem+json raised as :class:`SlamdError`."""

from __future__ import annotations

import http.client
import json
import select
import ssl
import time
import urllib.parse
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

from .errors import SlamdError
from .models import (
    Covariance,
    Event,
    Map,
    PoseEstimate,
    SessionInfo,
    SessionList,
    State,
    Step,
    StepsReply,
    Trajectory,
)

Json = Dict[str, Any]


class Client:
    """A client for the slamd server at ``base_url`` (``http://host:port`` or ``https://…``).

    ``token``: a bearer token, when the server runs with ``--tokens``. ``timeout``: seconds per
    request. ``cafile``: a CA bundle (or a self-signed certificate) to trust for ``https``.
    """

    #: Every route of the API this client has a method for, as (method, path template). A test
    #: checks it against ``api/openapi.yaml``, so a route added to the server without a method
    #: here fails the suite.
    ROUTES: List[Tuple[str, str]] = [
        ("GET", "/healthz"),
        ("GET", "/metrics"),
        ("POST", "/v1/admin/drain"),
        ("GET", "/openapi.yaml"),
        ("POST", "/v1/sessions"),
        ("GET", "/v1/sessions"),
        ("GET", "/v1/sessions/{id}"),
        ("DELETE", "/v1/sessions/{id}"),
        ("POST", "/v1/sessions/import"),
        ("GET", "/v1/sessions/{id}/export"),
        ("GET", "/v1/sessions/{id}/export.mcap"),
        ("POST", "/v1/sessions/{id}/steps"),
        ("POST", "/v1/sessions/{id}/controls"),
        ("POST", "/v1/sessions/{id}/observations"),
        ("GET", "/v1/sessions/{id}/pose"),
        ("GET", "/v1/sessions/{id}/map"),
        ("GET", "/v1/sessions/{id}/covariance"),
        ("GET", "/v1/sessions/{id}/state"),
        ("GET", "/v1/sessions/{id}/trajectory"),
        ("GET", "/v1/sessions/{id}/stats"),
        ("GET", "/v1/sessions/{id}/events"),
        ("POST", "/v1/sessions/{id}/robots/{robot}/steps"),
        ("GET", "/v1/sessions/{id}/robots/{robot}/pose"),
        ("GET", "/v1/sessions/{id}/robots/{robot}/trajectory"),
    ]

    def __init__(
        self,
        base_url: str,
        token: Optional[str] = None,
        timeout: float = 30.0,
        cafile: Optional[str] = None,
    ) -> None:
        u = urllib.parse.urlsplit(base_url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self._scheme = u.scheme
        self._host = u.hostname
        self._port = u.port or (443 if u.scheme == "https" else 80)
        self._prefix = u.path.rstrip("/")
        self.token = token
        self.timeout = timeout
        self._ssl = ssl.create_default_context(cafile=cafile) if u.scheme == "https" else None
        self._conn: Optional[http.client.HTTPConnection] = None

    # ---- transport ------------------------------------------------------------------------

    def _connect(self) -> http.client.HTTPConnection:
        if self._scheme == "https":
            return http.client.HTTPSConnection(
                self._host, self._port, timeout=self.timeout, context=self._ssl
            )
        return http.client.HTTPConnection(self._host, self._port, timeout=self.timeout)

    def _headers(self, extra: Optional[Dict[str, str]] = None) -> Dict[str, str]:
        h = {"Accept": "application/json"}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        h.update(extra or {})
        return h

    def request(
        self,
        method: str,
        path: str,
        body: Optional[Any] = None,
        query: Optional[Dict[str, Any]] = None,
        headers: Optional[Dict[str, str]] = None,
    ) -> Tuple[int, Dict[str, str], bytes]:
        """Sends one request (``path`` starting with ``/``) and returns (status, headers,
        body) for any status below 400; a 4xx/5xx is raised as :class:`SlamdError`. For calls
        this client has no method for."""
        url = self._prefix + path
        if query:
            q = {k: _query_value(v) for k, v in query.items() if v is not None}
            if q:
                url += "?" + urllib.parse.urlencode(q)
        data = None
        hdrs = self._headers(headers)
        if body is not None:
            data = json.dumps(body, allow_nan=False).encode()
            hdrs["Content-Type"] = "application/json"
        # A pooled connection the server closed is retried once on a fresh one; anything else
        # is the caller's to retry (it may have reached the server).
        # A kept connection the server has closed since (idle timeout) is noticed before it is
        # used: sending on it would fail a request that may not be repeatable.
        if self._conn is not None and _dropped(self._conn):
            self.close()
        # A kept connection that fails before any answer is retried once on a fresh one, for
        # idempotent methods only: a POST may have reached the server (steps are retried
        # safely by :meth:`Session.post_steps`, which resends their seqs).
        idempotent = method in ("GET", "HEAD", "DELETE", "OPTIONS")
        for attempt in (0, 1):
            fresh = self._conn is None
            if fresh:
                self._conn = self._connect()
            conn = self._conn
            try:
                conn.request(method, url, body=data, headers=hdrs)
                res = conn.getresponse()
                payload = res.read()
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError) as e:
                self.close()
                if fresh or attempt == 1 or not idempotent:
                    raise SlamdError(0, "transport", str(e)) from e
                continue
            except (OSError, http.client.HTTPException) as e:
                self.close()
                raise SlamdError(0, "transport", str(e)) from e
            resp_headers = {k.lower(): v for k, v in res.getheaders()}
            if resp_headers.get("connection", "").lower() == "close":
                self.close()
            if res.status >= 400:
                raise _problem(res.status, resp_headers, payload)
            return res.status, resp_headers, payload
        raise AssertionError("unreachable")

    def close(self) -> None:
        """Closes the pooled connection (the next request opens another)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _json(self, method: str, path: str, body: Any = None, **query: Any) -> Any:
        status, _, payload = self.request(method, path, body=body, query=query)
        return json.loads(payload) if payload else None

    # ---- server ---------------------------------------------------------------------------

    def health(self) -> Json:
        """``GET /healthz``: ``{"status": "ok", "sessions": …, "version": …}``."""
        return self._json("GET", "/healthz")

    def metrics(self) -> str:
        """``GET /metrics``: Prometheus text (admin tokens only, with a tokens file)."""
        return self.request("GET", "/metrics")[2].decode()

    def drain(self) -> Json:
        """``POST /v1/admin/drain`` (admin): a node of a cluster hands its sessions to the
        others; ``{"draining": …, "sessions": …}`` at once, ``health()["store"]`` follows it."""
        return self._json("POST", "/v1/admin/drain")

    def openapi(self) -> str:
        """``GET /openapi.yaml``: the API's contract."""
        return self.request("GET", "/openapi.yaml")[2].decode()

    # ---- sessions -------------------------------------------------------------------------

    def create_session(self, config: Optional[Json] = None, **fields: Any) -> "Session":
        """``POST /v1/sessions``. Settings as a dict and/or keyword arguments (``name=``,
        ``motion=``, ``sensor=``, ``association=``, ``robots=``, …; see the OpenAPI
        ``SessionConfig``); every one is optional."""
        body = dict(config or {})
        body.update(fields)
        info = SessionInfo.from_json(self._json("POST", "/v1/sessions", body))
        return Session(self, info.id, info)

    def sessions(self) -> SessionList:
        """``GET /v1/sessions``: the caller's sessions, and failed ones."""
        return SessionList.from_json(self._json("GET", "/v1/sessions"))

    def session(self, id: str) -> "Session":
        """A handle on an existing session (``GET /v1/sessions/{id}``, so a wrong id raises
        ``session_not_found`` here)."""
        s = Session(self, id)
        s.refresh()
        return s

    def import_session(self, export: Json) -> "Session":
        """``POST /v1/sessions/import``: a document from :meth:`Session.export`, here or from
        another server; the new session has a new id."""
        info = SessionInfo.from_json(self._json("POST", "/v1/sessions/import", export))
        return Session(self, info.id, info)


class Session:
    """One session on the server: its steps, reads and event stream."""

    def __init__(self, client: Client, id: str, info: Optional[SessionInfo] = None) -> None:
        self.client = client
        self.id = id
        self.info = info
        #: The last seq this handle knows was applied (from the server's answers).
        self.last_seq: Optional[int] = info.seq if info else None

    def __repr__(self) -> str:
        return f"Session({self.id!r})"

    @property
    def _path(self) -> str:
        return f"/v1/sessions/{urllib.parse.quote(self.id, safe='')}"

    def refresh(self) -> SessionInfo:
        """``GET /v1/sessions/{id}``: settings (resolved), version, seq, stats."""
        self.info = SessionInfo.from_json(self.client._json("GET", self._path))
        self.last_seq = self.info.seq
        return self.info

    def delete(self) -> None:
        """``DELETE /v1/sessions/{id}``."""
        self.client.request("DELETE", self._path)

    def export(self) -> Json:
        """``GET /v1/sessions/{id}/export``: settings and full state, for :meth:`Client.import_session`."""
        return self.client._json("GET", self._path + "/export")

    def export_mcap(self) -> bytes:
        """``GET /v1/sessions/{id}/export.mcap``: the trajectory and map as an MCAP file in
        Foxglove's well-known schemas (docs/interop.md); read it with the ``mcap`` package."""
        return self.client.request("GET", self._path + "/export.mcap")[2]

    # ---- steps ----------------------------------------------------------------------------

    def post_steps(
        self,
        steps: Sequence[Union[Step, Json]],
        retries: int = 3,
        backoff: float = 0.2,
    ) -> StepsReply:
        """``POST /v1/sessions/{id}/steps``: the batch is applied whole or not at all.

        Steps without a ``seq`` are numbered after the last seq this handle knows of, so a
        batch whose answer was lost can be sent again safely: up to ``retries`` times on a
        transport error, 503 ``storage_unavailable`` or 429 ``rate_limited`` (waiting
        ``Retry-After`` or an exponential ``backoff``), and the steps the server had applied
        come back ``duplicate`` rather than being applied twice.
        """
        wire = []
        nxt = self._next_seq()
        for s in steps:
            d = s.to_json() if isinstance(s, Step) else dict(s)
            if d.get("seq") is None:
                d["seq"] = nxt
            nxt = d["seq"] + 1
            wire.append(d)
        reply = self._retrying(lambda: self.client._json("POST", self._path + "/steps", {"steps": wire}), retries, backoff)
        return self._answered(StepsReply.from_json(reply))

    def step(self, control: Any = None, observations: Sequence[Any] = (), **kw: Any) -> StepsReply:
        """One step (see :meth:`post_steps`)."""
        return self.post_steps([Step(control=control, observations=list(observations), **kw)])

    def post_control(self, control: Any, seq: Optional[int] = None, stamp: Optional[float] = None) -> StepsReply:
        """``POST /v1/sessions/{id}/controls``: one prediction-only step, numbered and retried
        as in :meth:`post_steps`."""
        return self._post_one("/controls", {"control": control.to_json()}, seq, stamp)

    def post_observations(
        self, observations: Sequence[Any], seq: Optional[int] = None, stamp: Optional[float] = None
    ) -> StepsReply:
        """``POST /v1/sessions/{id}/observations``: one update-only step, numbered and retried
        as in :meth:`post_steps`."""
        return self._post_one("/observations", {"observations": [o.to_json() for o in observations]}, seq, stamp)

    def _next_seq(self) -> int:
        if self.last_seq is None and self.info is None:
            self.refresh()
        return (self.last_seq or 0) + 1

    def _post_one(self, route: str, body: Json, seq: Optional[int], stamp: Optional[float],
                  retries: int = 3, backoff: float = 0.2) -> StepsReply:
        body["seq"] = seq if seq is not None else self._next_seq()
        if stamp is not None:
            body["stamp"] = stamp
        reply = self._retrying(lambda: self.client._json("POST", self._path + route, body), retries, backoff)
        return self._answered(StepsReply.from_json(reply))

    def _answered(self, out: StepsReply) -> StepsReply:
        if out.seq is not None:
            self.last_seq = out.seq
        return out

    def _retrying(self, send: Any, retries: int, backoff: float) -> Any:
        for attempt in range(retries + 1):
            try:
                return send()
            except SlamdError as e:
                if not e.retryable or attempt == retries:
                    raise
                time.sleep(e.retry_after if e.retry_after is not None else backoff * 2**attempt)
        raise AssertionError("unreachable")

    # ---- reads ----------------------------------------------------------------------------

    def pose(self) -> PoseEstimate:
        """``GET /pose``: the pose and its 3×3 covariance."""
        return PoseEstimate.from_json(self.client._json("GET", self._path + "/pose"))

    def pose_ros(self) -> Json:
        """``GET /pose?format=ros``: a ROS ``PoseWithCovariance`` (6×6 row-major)."""
        return self.client._json("GET", self._path + "/pose", format="ros")

    def map(self) -> Map:
        """``GET /map``: every landmark with its covariance and 95 % ellipse."""
        return Map.from_json(self.client._json("GET", self._path + "/map"))

    def covariance(self, *of: str) -> Covariance:
        """``GET /covariance?of=…``: the joint block of ``robot``, ``robot:NAME`` and landmark
        ids, in that order."""
        return Covariance.from_json(self.client._json("GET", self._path + "/covariance", of=",".join(of)))

    def state(self, max: Optional[int] = None) -> State:
        """``GET /state``: the full mean and covariance (refused past ``max`` components)."""
        return State.from_json(self.client._json("GET", self._path + "/state", max=max))

    def trajectory(
        self, since: Optional[int] = None, limit: Optional[int] = None, smoothed: bool = False
    ) -> Trajectory:
        """``GET /trajectory``: kept poses after ``since``, at most ``limit``; ``smoothed`` for
        a session with a fixed-lag smoother."""
        return Trajectory.from_json(
            self.client._json(
                "GET", self._path + "/trajectory", since=since, limit=limit,
                smoothed=True if smoothed else None,
            )
        )

    def trajectory_tum(self, smoothed: bool = False) -> str:
        """``GET /trajectory?format=tum``: the whole kept trajectory as TUM text
        (``t x y z qx qy qz qw`` lines after a ``#`` header), for ``evo`` and other tools."""
        query = {"format": "tum", "smoothed": True if smoothed else None}
        return self.client.request("GET", self._path + "/trajectory", query=query)[2].decode()

    def stats(self) -> Json:
        """``GET /stats``: counters, NIS, timings, memory."""
        return self.client._json("GET", self._path + "/stats")

    def events(self, last_event_id: Optional[str] = None, timeout: Optional[float] = None) -> Iterator[Event]:
        """``GET /events``: the Server-Sent Events of applied batches, as an iterator (it ends
        when the server closes the stream). ``last_event_id`` resumes after that event.
        Uses a connection of its own, so the client stays usable meanwhile."""
        c = self.client
        conn = c._connect()
        if timeout is not None:
            conn.timeout = timeout
        headers = c._headers({"Accept": "text/event-stream"})
        if last_event_id is not None:
            headers["Last-Event-ID"] = last_event_id
        try:
            conn.request("GET", c._prefix + self._path + "/events", headers=headers)
            res = conn.getresponse()
            if res.status >= 400:
                raise _problem(res.status, {k.lower(): v for k, v in res.getheaders()}, res.read())
            yield from _sse(res)
        finally:
            conn.close()

    # ---- robots ---------------------------------------------------------------------------

    def robot(self, name: str) -> "Robot":
        """One robot of a multi-robot session."""
        return Robot(self, name)


class Robot:
    """A robot of a multi-robot session: its own steps (stamped; reordered by the server) and
    reads."""

    def __init__(self, session: Session, name: str) -> None:
        self.session = session
        self.name = name
        self.last_seq: Optional[int] = None

    @property
    def _path(self) -> str:
        return f"{self.session._path}/robots/{urllib.parse.quote(self.name, safe='')}"

    def post_steps(
        self, steps: Sequence[Union[Step, Json]], flush: bool = False, retries: int = 3,
        backoff: float = 0.2,
    ) -> StepsReply:
        """``POST …/robots/{robot}/steps``: accepted whole, queued and applied in stamp order
        with every robot's steps; ``flush`` applies everything queued now."""
        wire = [s.to_json() if isinstance(s, Step) else dict(s) for s in steps]
        body: Json = {"steps": wire}
        if flush:
            body["flush"] = True
        reply = self.session._retrying(
            lambda: self.session.client._json("POST", self._path + "/steps", body), retries, backoff
        )
        return StepsReply.from_json(reply)

    def pose(self) -> Json:
        """``GET …/robots/{robot}/pose``: this robot's pose, covariance and ellipse."""
        return self.session.client._json("GET", self._path + "/pose")

    def trajectory(
        self, since: Optional[int] = None, limit: Optional[int] = None, smoothed: bool = False
    ) -> Trajectory:
        """``GET …/robots/{robot}/trajectory``."""
        return Trajectory.from_json(
            self.session.client._json(
                "GET", self._path + "/trajectory", since=since, limit=limit,
                smoothed=True if smoothed else None,
            )
        )


def _dropped(conn: http.client.HTTPConnection) -> bool:
    """Whether the peer closed a kept connection: an idle socket that reads as ready has EOF
    (or stray bytes) waiting, and either way cannot carry the next request."""
    sock = conn.sock
    if sock is None:
        return True
    try:
        ready, _, _ = select.select([sock], [], [], 0)
    except (OSError, ValueError):
        return True
    return bool(ready)


def _query_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def _problem(status: int, headers: Dict[str, str], payload: bytes) -> SlamdError:
    retry_after = None
    if "retry-after" in headers:
        try:
            retry_after = float(headers["retry-after"])
        except ValueError:
            pass
    try:
        p = json.loads(payload)
        if not isinstance(p, dict):
            raise ValueError
    except ValueError:
        return SlamdError(status, "http_error", payload.decode(errors="replace")[:500], None, retry_after)
    return SlamdError(status, p.get("code", "http_error"), p.get("detail", ""), p, retry_after)


def _sse(res: http.client.HTTPResponse) -> Iterator[Event]:
    event, eid, data = "message", None, []
    while True:
        line = res.readline()
        if not line:
            return
        text = line.decode().rstrip("\r\n")
        if text == "":
            if data:
                raw = "\n".join(data)
                try:
                    decoded: Any = json.loads(raw)
                except ValueError:
                    decoded = raw
                yield Event(event, eid, decoded)
            event, data = "message", []
            continue
        if text.startswith(":"):
            continue
        name, _, value = text.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            event = value
        elif name == "id":
            eid = value
        elif name == "data":
            data.append(value)
