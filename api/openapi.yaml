openapi: 3.1.0
info:
  title: slamd REST API
  description: EKF-SLAM sessions over HTTP/JSON. Metres, radians, seconds; matrices are row-major nested arrays. Errors are application/problem+json with a stable snake_case `code`.
  license:
    name: MIT OR Apache-2.0
    identifier: MIT OR Apache-2.0
  version: '1'
paths:
  /healthz:
    get:
      tags:
      - ops
      summary: Liveness.
      operationId: healthz
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
  /metrics:
    get:
      tags:
      - ops
      summary: Prometheus metrics.
      operationId: metrics
      responses:
        '200':
          description: Prometheus text format 0.0.4
          content:
            text/plain:
              schema:
                type: string
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/admin/drain:
    post:
      tags:
      - ops
      summary: |-
        Drains this node: no new sessions, no takeovers, its sessions handed to the other nodes
        (see `sessions/registry/drain.rs`). Answered at once; the handover goes on in the
        background (`/healthz`: `store.draining`, `store.owned`).
      operationId: drain
      responses:
        '202':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/DrainDto'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: an admin token is needed'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions:
    get:
      tags:
      - sessions
      summary: Lists sessions with their counts.
      operationId: list_sessions
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionList'
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
    post:
      tags:
      - sessions
      summary: Creates a session; every field of the body is optional (an empty body takes all defaults).
      operationId: create_session
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SessionConfig'
        required: true
      responses:
        '201':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '400':
          description: 'invalid_json: the body is not JSON'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large (see --max-body-bytes)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: invalid_config, invalid_covariance, invalid_body, non_finite_number
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: storage_unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/import:
    post:
      tags:
      - sessions
      summary: Creates a new session (new id) from an export document; its state is the exported one.
      operationId: import_session
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/SessionExport'
        required: true
      responses:
        '201':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '400':
          description: 'invalid_json: the body is not JSON'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large (raise --max-body-bytes for large maps)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: invalid_import, unsupported_export_version, invalid_config, invalid_covariance, invalid_body, non_finite_number
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: storage_unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}:
    get:
      tags:
      - sessions
      summary: A session's resolved config and stats.
      operationId: get_session
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionInfo'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
    delete:
      tags:
      - sessions
      summary: Deletes a session; its event streams end.
      operationId: delete_session
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      responses:
        '204':
          description: Deleted, with its stored data
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: storage_unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}/controls:
    post:
      tags:
      - steps
      summary: One prediction-only step.
      operationId: post_controls
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ControlRequest'
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StepsResponse'
        '400':
          description: 'invalid_json: the body is not JSON'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found (also for another owner's session)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'request_timeout: the body or the batch''s turn behind the session''s earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'robot_required: a multi-robot session takes steps per robot'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large (see --max-body-bytes)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: As for /steps
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}/covariance:
    get:
      tags:
      - read
      summary: The joint covariance block of the named entities, read under the short filter lock.
      operationId: get_covariance
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: of
        in: query
        description: |-
          Comma-separated entities: `robot` (x, y, θ; the first robot of a multi-robot session),
          `robot:<name>` (a named robot's x, y, θ) or a landmark id (x, y). Repeats are
          allowed and repeat rows. A landmark literally named `robot`, or with a comma in its
          name, cannot be addressed here (use `/state`).
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CovarianceResponse'
        '304':
          description: Not modified
        '400':
          description: invalid_query
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found, unknown_landmark
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: state_too_large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/events:
    get:
      tags:
      - sessions
      summary: Streams a session's applied batches.
      operationId: events
      parameters:
      - name: id
        in: path
        description: Session id
        required: true
        schema:
          type: string
      - name: Last-Event-ID
        in: header
        description: Resume after this version
        required: false
        schema:
          type:
          - integer
          - 'null'
          format: int64
          minimum: 0
      responses:
        '200':
          description: 'text/event-stream of `batch` events (data: BatchEventDto)'
          content:
            text/event-stream:
              schema:
                $ref: '#/components/schemas/SseFrame'
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: No such session
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/export:
    get:
      tags:
      - sessions
      summary: |-
        The whole session (settings and full state) as one JSON document for
        `POST /v1/sessions/import`, here or on another server.
      operationId: export_session
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/SessionExport'
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: session_failed, state_not_exportable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/export.mcap:
    get:
      tags:
      - sessions
      summary: |-
        The session as an MCAP file: its kept trajectory (a pose and a transform per point, at the
        step's time: its stamp, else the sum of `dt` from the start), its current map and the
        trajectory as line strips, in Foxglove's well-known schemas with protobuf encoding (see
        docs/interop.md). Weak ETag of the session version; `HEAD` answers the headers alone.
      operationId: export_mcap
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      responses:
        '200':
          description: An MCAP file (chunked, uncompressed, indexed)
          content:
            application/vnd.mcap:
              schema:
                $ref: '#/components/schemas/McapFile'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: session_failed
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'memory_budget_exceeded: the server''s memory budget has no room for the file now'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/map:
    get:
      tags:
      - read
      summary: Landmarks, confirmed and provisional, with 95 % ellipses; with `bbox`, those in a window.
      operationId: get_map
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: bbox
        in: query
        description: |-
          `xmin,ymin,xmax,ymax` [m]: only the landmarks whose estimate is inside this window
          (edges included), for views of big maps; the robots are listed as without it.
        required: false
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/MapResponse'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: an unknown query parameter'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'invalid_bbox: not four finite numbers xmin,ymin,xmax,ymax in order'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/observations:
    post:
      tags:
      - steps
      summary: One update-only step (no motion).
      operationId: post_observations
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ObservationsRequest'
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StepsResponse'
        '400':
          description: 'invalid_json: the body is not JSON'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found (also for another owner's session)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'request_timeout: the body or the batch''s turn behind the session''s earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'robot_required: a multi-robot session takes steps per robot'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large (see --max-body-bytes)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: As for /steps
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}/pose:
    get:
      tags:
      - read
      summary: The pose and its covariance, from the published snapshot.
      operationId: get_pose
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: format
        in: query
        description: '`plain` (default) or `ros`.'
        required: false
        schema:
          $ref: '#/components/schemas/PoseFormat'
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PoseReply'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: a malformed or unknown query parameter'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/robots/{robot}/pose:
    get:
      tags:
      - read
      summary: One robot's pose and covariance, from the published snapshot.
      operationId: get_robot_pose
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: robot
        in: path
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RobotPoseDto'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found, unknown_robot
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'not_multi_robot: the session has a single robot'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/robots/{robot}/steps:
    post:
      tags:
      - steps
      summary: Posts one robot's steps to a multi-robot session.
      operationId: post_robot_steps
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: robot
        in: path
        required: true
        schema:
          type: string
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/RobotStepsRequest'
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RobotStepsResponse'
        '400':
          description: 'invalid_json: the body is not JSON'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found, unknown_robot
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'request_timeout: the body or the batch''s turn behind the session''s earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'stamp_too_old: a step is older than the last applied one (or than its robot''s last accepted one); nothing was accepted. not_multi_robot'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large (see --max-body-bytes)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'missing_stamp, self_sighting, unknown_robot, and everything /steps refuses: empty_batch, invalid_body, invalid_landmark_name, memory_budget_exceeded, missing_landmark, missing_signature, negative_dt, negative_range, non_finite_number, non_finite_state, seq_gap_too_large, steering_out_of_range, too_many_landmarks, too_many_sightings, too_many_steps, value_out_of_range, wrong_control'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: storage_unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}/robots/{robot}/trajectory:
    get:
      tags:
      - read
      summary: One robot's pose history, oldest first (indices count every robot's steps).
      operationId: get_robot_trajectory
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: robot
        in: path
        required: true
        schema:
          type: string
      - name: since
        in: query
        description: Only poses with `index` above this.
        required: false
        schema:
          type: integer
          format: int64
          minimum: 0
      - name: limit
        in: query
        description: Most poses returned; default 10000, at most 100000.
        required: false
        schema:
          type: integer
          minimum: 0
      - name: smoothed
        in: query
        description: |-
          Each pose as the session's fixed-lag smoother has it now (final once the smoother's
          lag has passed it) instead of as it was filtered; 409 `no_smoother` for a session
          created without `smoother`. Default false.
        required: false
        schema:
          type: boolean
      - name: format
        in: query
        description: |-
          `json` (default) or `tum`: the whole kept trajectory (not paged: no `since` or
          `limit`) of one robot as a TUM file, `text/plain` lines `t x y z qx qy qz qw` (z = 0,
          yaw-only quaternion; t the step's stamp, or the sum of `dt` from the start for a step
          without one). A multi-robot session's TUM trajectory is per robot
          (`/robots/{robot}/trajectory?format=tum`).
        required: false
        schema:
          $ref: '#/components/schemas/TrajectoryFormat'
      responses:
        '200':
          description: JSON pages, or with `format=tum` a TUM file
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TrajectoryResponse'
            text/plain:
              schema:
                type: string
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: a malformed or unknown query parameter'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found, unknown_robot
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'not_multi_robot: the session has a single robot; no_smoother: `smoothed=true` of a session without a smoother'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/state:
    get:
      tags:
      - read
      summary: The full mean and covariance, refused beyond `max` (`state_too_large`).
      operationId: get_state
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: max
        in: query
        description: Largest state dimension the caller accepts; default 2003, at most 4003.
        required: false
        schema:
          type: integer
          minimum: 0
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StateResponse'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: a malformed or unknown query parameter'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: state_too_large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'memory_budget_exceeded: the server''s memory budget has no room for the copy now'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/stats:
    get:
      tags:
      - read
      summary: Counters, NIS average and timings.
      operationId: get_stats
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StatsResponse'
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: this route takes no query parameters'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
  /v1/sessions/{id}/steps:
    post:
      tags:
      - steps
      summary: Applies a batch of steps, whole or not at all.
      operationId: post_steps
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/StepsRequest'
        required: true
      responses:
        '200':
          description: ''
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StepsResponse'
        '400':
          description: invalid_json
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'request_timeout: the body or the batch''s turn behind the session''s earlier batches took longer than --request-timeout; nothing was applied (a batch that got its turn is answered when done)'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'robot_required: a multi-robot session takes steps per robot'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: body_too_large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: empty_batch, invalid_body, invalid_landmark_name, memory_budget_exceeded, missing_landmark, missing_signature, negative_dt, negative_range, non_finite_number, non_finite_state, seq_gap_too_large, steering_out_of_range, too_many_landmarks, too_many_sightings, too_many_steps, value_out_of_range, wrong_control
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'storage_unavailable: the batch could not be logged (disk full, I/O error) and was not applied; retry'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/sessions/{id}/trajectory:
    get:
      tags:
      - read
      summary: The pose history, oldest first (the server keeps the newest 100000 by default).
      operationId: get_trajectory
      parameters:
      - name: id
        in: path
        required: true
        schema:
          type: string
      - name: since
        in: query
        description: Only poses with `index` above this.
        required: false
        schema:
          type: integer
          format: int64
          minimum: 0
      - name: limit
        in: query
        description: Most poses returned; default 10000, at most 100000.
        required: false
        schema:
          type: integer
          minimum: 0
      - name: smoothed
        in: query
        description: |-
          Each pose as the session's fixed-lag smoother has it now (final once the smoother's
          lag has passed it) instead of as it was filtered; 409 `no_smoother` for a session
          created without `smoother`. Default false.
        required: false
        schema:
          type: boolean
      - name: format
        in: query
        description: |-
          `json` (default) or `tum`: the whole kept trajectory (not paged: no `since` or
          `limit`) of one robot as a TUM file, `text/plain` lines `t x y z qx qy qz qw` (z = 0,
          yaw-only quaternion; t the step's stamp, or the sum of `dt` from the start for a step
          without one). A multi-robot session's TUM trajectory is per robot
          (`/robots/{robot}/trajectory?format=tum`).
        required: false
        schema:
          $ref: '#/components/schemas/TrajectoryFormat'
      responses:
        '200':
          description: JSON pages, or with `format=tum` a TUM file
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TrajectoryResponse'
            text/plain:
              schema:
                type: string
        '304':
          description: Not modified
        '400':
          description: 'invalid_query: a malformed or unknown query parameter'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: 'unauthorized: no token, or an unknown one'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '403':
          description: 'forbidden: the token''s role does not allow this request'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: session_not_found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'no_smoother: `smoothed=true` of a session without a smoother'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate_limited (see Retry-After), or a quota such as too_many_sessions
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
      - access_token: []
components:
  schemas:
    AssociationModeName:
      type: string
      description: Association mode.
      enum:
      - known
      - nearest
      - jcbb
    AssociationSettings:
      type: object
      description: Association and gates; every gate is a χ² probability in (0, 1].
      properties:
        match_gate:
          type:
          - number
          - 'null'
          format: double
          description: 'Unknown modes: a sighting may match inside it; default 0.99.'
          default: 0.99
        mode:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/AssociationModeName'
            description: Default `known`.
          default: known
        new_landmark_gate:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Unknown modes: beyond it for every landmark a sighting starts a new one; default
            0.9999; must not be below `match_gate`.
          default: 0.9999
        outlier_gate:
          type:
          - number
          - 'null'
          format: double
          description: Sightings beyond it are `rejected`; default 0.9999, `1` disables the gate.
          default: 0.9999
      additionalProperties: false
    BatchEventDto:
      type: object
      description: The `data` of an SSE `batch` event (its `id` is `version`).
      required:
      - version
      - pose
      - steps_applied
      - changed
      - removed
      properties:
        changed:
          type: array
          items:
            $ref: '#/components/schemas/LandmarkDto'
          description: |-
            Landmarks a sighting of the batch touched, as they are now (the rest moved only
            through correlations; read the map for them).
        pose:
          $ref: '#/components/schemas/PoseDto'
          description: Pose after the batch.
        removed:
          type: array
          items:
            type: string
          description: Landmarks pruned.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: Stamp of the last applied step that had one.
        steps_applied:
          type: integer
          description: Steps applied.
          minimum: 0
        version:
          type: integer
          format: int64
          description: Session version after the batch.
          minimum: 0
    ControlDto:
      type: object
      description: |-
        A control. Give the fields of the session's model: velocity `v, w, dt`; odometry
        `rot1, trans, rot2, dt` or `from, to, dt`; ackermann `speed, steer, dt`. `dt` ≥ 0 [s].
      properties:
        dt:
          type:
          - number
          - 'null'
          format: double
          description: 'Duration [s], required, ≥ 0 (0: sightings at the same instant as the last step).'
        from:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PoseDto'
            description: 'Odometry: the previous odometry pose (with `to`, instead of rot1/trans/rot2).'
        rot1:
          type:
          - number
          - 'null'
          format: double
          description: 'Odometry: first rotation [rad].'
        rot2:
          type:
          - number
          - 'null'
          format: double
          description: 'Odometry: second rotation [rad].'
        speed:
          type:
          - number
          - 'null'
          format: double
          description: 'Ackermann: encoder speed [m/s].'
        steer:
          type:
          - number
          - 'null'
          format: double
          description: 'Ackermann: steering angle [rad].'
        to:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PoseDto'
            description: 'Odometry: the current odometry pose.'
        trans:
          type:
          - number
          - 'null'
          format: double
          description: 'Odometry: translation [m].'
        v:
          type:
          - number
          - 'null'
          format: double
          description: 'Velocity: translational velocity [m/s].'
        w:
          type:
          - number
          - 'null'
          format: double
          description: 'Velocity: rotational velocity [rad/s].'
      additionalProperties: false
    ControlRequest:
      type: object
      description: 'Body of `POST /v1/sessions/{id}/controls`: one prediction-only step.'
      required:
      - control
      properties:
        control:
          $ref: '#/components/schemas/ControlDto'
          description: The control.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: As in a step.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: As in a step.
      additionalProperties: false
    CovarianceResponse:
      type: object
      description: A joint covariance block.
      required:
      - version
      - of
      - labels
      - matrix
      properties:
        labels:
          type: array
          items:
            type: string
          description: 'Row (and column) labels: `robot.x`, `robot.y`, `robot.theta`, `<id>.x`, `<id>.y`.'
        matrix:
          $ref: '#/components/schemas/Vec'
          description: The block, row-major.
        of:
          type: array
          items:
            type: string
          description: The entities asked for, in order.
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    DrainDto:
      type: object
      description: What `POST /v1/admin/drain` answers.
      required:
      - draining
      - sessions
      properties:
        draining:
          type: boolean
          description: 'Whether the node is draining (false: a node of one, with nothing to hand over to).'
        sessions:
          type: integer
          description: Sessions it held when the drain began; `/healthz` shows how many it still owns.
          minimum: 0
    EllipseDto:
      type: object
      description: The 95 % confidence ellipse of a landmark position.
      required:
      - confidence
      - semi_major
      - semi_minor
      - angle
      properties:
        angle:
          type: number
          format: double
          description: Angle of the major axis from world x [rad], in (−π/2, π/2].
        confidence:
          type: number
          format: double
          description: 0.95.
        semi_major:
          type: number
          format: double
          description: √(χ²₂(0.95) λ_max) [m], χ²₂(0.95) ≈ 5.991.
        semi_minor:
          type: number
          format: double
          description: √(χ²₂(0.95) λ_min) [m].
    FailedSessionDto:
      type: object
      description: A stored session that could not be recovered.
      required:
      - id
      - created_at
      - reason
      properties:
        codes:
          type: array
          items:
            type: string
          description: |-
            What is wrong with its data, one stable code per kind of problem met, in the order met:
            `spec_checksum`, `spec_undecodable`, `spec_invalid`, `checkpoint_damaged`,
            `checkpoint_unrestorable`, `trajectory_damaged`, `batch_logged_twice`, `batches_missing`,
            `batch_checksum`, `batch_undecodable`, `batch_unreplayable`, `acknowledged_batches_lost`,
            `database_unreadable`.
        created_at:
          type: number
          format: double
          description: Creation time [s since the Unix epoch].
        id:
          type: string
          description: Session id.
        name:
          type:
          - string
          - 'null'
          description: Its label, if its settings were readable.
        reason:
          type: string
          description: What is wrong with its data, in words.
    GateConsensusSettings:
      type: object
      description: |-
        The outlier gate's refusals weighed together, for sightings the client names. One named
        sighting past the outlier gate is a misread or a wrong name, and is refused. When sightings
        of `landmarks` distinct landmarks have been refused within `window_s` seconds of a robot's
        control time, with no scan in between most of whose sightings passed, the robot's estimate
        is what is wrong (a filter confident and wrong refuses every landmark it sees): its refused
        sightings are applied with the rest, scan by scan, until most of a scan passes. One
        landmark refused again and again counts once; a misread beside its true reading not at all. Needs `update: joint`. Default off; the
        MRCLAM replay turns it on.
      properties:
        landmarks:
          type:
          - integer
          - 'null'
          format: int32
          description: Distinct landmarks refused together that mean the pose is lost, at least 2; default 3.
          minimum: 0
        window_s:
          type:
          - number
          - 'null'
          format: double
          description: Seconds of control time over which refusals count together, default 1.
      additionalProperties: false
    Health:
      type: object
      description: Liveness.
      required:
      - status
      - sessions
      - version
      properties:
        sessions:
          type: integer
          description: Live sessions.
          minimum: 0
        status:
          type: string
          description: '`ok`.'
        store:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/StoreHealthDto'
            description: |-
              With a shared store (`--store postgres://…`): whether this node reaches it and how many
              sessions it owns. Absent with the embedded store or in memory.
        version:
          type: string
          description: Server version.
    Initiation:
      type: string
      description: Where a new feature waits for confirmation.
      enum:
      - provisional
      - tentative
    LandmarkDto:
      type: object
      description: A landmark.
      required:
      - id
      - x
      - y
      - covariance
      - status
      - observations
      - ellipse
      properties:
        covariance:
          $ref: '#/components/schemas/Vec'
          description: 2×2 over x, y.
        ellipse:
          $ref: '#/components/schemas/EllipseDto'
          description: 95 % ellipse.
        id:
          type: string
          description: Its name.
        observations:
          type: integer
          format: int64
          description: Sightings that went into it.
          minimum: 0
        status:
          $ref: '#/components/schemas/LandmarkStatusDto'
          description: Confirmed or provisional.
        x:
          type: number
          format: double
          description: '[m].'
        y:
          type: number
          format: double
          description: '[m].'
    LandmarkStatusDto:
      type: string
      description: Confirmed or provisional.
      enum:
      - confirmed
      - provisional
    LandmarksConfig:
      type: object
      description: Provisional landmarks, pruning and the map limit. Also accepted as `limits`.
      properties:
        confirm_after:
          type:
          - integer
          - 'null'
          format: int32
          description: |-
            Sightings a new feature needs before it is confirmed: default 1 in `known` mode, 5 in
            `nearest` and `jcbb` with `initiation: tentative` (their default), 3 with
            `initiation: provisional`.
          default: 1
          minimum: 0
        initiation:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/Initiation'
            description: |-
              Where a new feature waits for its `confirm_after` sightings: `tentative` (the default
              in `nearest` and `jcbb`: in the state from its first sighting, so every sighting of it
              counts; marginalised out if it is not seen again, and merged into a landmark it turns
              out to be a second name of) or `provisional` (the default in `known` mode and with
              `local_area`: outside the state, the chapter's list; only the confirming sighting
              initialises it).
          default: provisional
        max_landmarks:
          type:
          - integer
          - 'null'
          description: Most landmarks in the state, default 2000 (bounded by the server's cap).
          default: 2000
          minimum: 0
        provisional_max_misses:
          type:
          - integer
          - 'null'
          format: int32
          description: |-
            Scans that should have seen a provisional feature but did not, beyond which it is
            forgotten (clutter does not recur); default 2.
          default: 2
          minimum: 0
        provisional_timeout:
          type:
          - integer
          - 'null'
          format: int64
          description: Steps a provisional feature survives unseen, default 10.
          default: 10
          minimum: 0
        prune:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PruneConfig'
            description: Pruning; absent or null keeps every landmark.
      additionalProperties: false
    LinearizationName:
      type: string
      description: Where landmark measurement Jacobians are evaluated.
      enum:
      - current
      - first_estimate
      - observability_constrained
    LocalAreaSettings:
      type: object
      description: |-
        The exact local-area mode (Guivant & Nebot's compressed EKF, docs/local-area.md): a step
        costs what the robot's area costs, not what the map costs, and the rest of the map is
        brought current exactly when the robot leaves its cell. Every answer is the dense filter's.
        One robot; not with a smoother or tentative initiation; association and pruning need a
        finite `sensor.max_range`. Default off.
      properties:
        cell_m:
          type:
          - number
          - 'null'
          format: double
          description: Side of the square cell the robot stays in while an area lasts [m], default 20.
        margin_m:
          type:
          - number
          - 'null'
          format: double
          description: |-
            How far beyond the cell the area's landmarks reach [m]; default the sensor's
            `max_range` plus a quarter of a cell (a cell when the range is unlimited).
      additionalProperties: false
    MapResponse:
      type: object
      description: The map.
      required:
      - version
      - landmarks
      properties:
        landmarks:
          type: array
          items:
            $ref: '#/components/schemas/LandmarkDto'
          description: Confirmed landmarks in state order, then provisional ones.
        robots:
          type: array
          items:
            $ref: '#/components/schemas/RobotPoseDto'
          description: 'Multi-robot sessions: every robot''s pose with its 95 % position ellipse.'
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    McapFile:
      type: string
      format: binary
      description: The bytes of an MCAP file, as the OpenAPI document describes a body of them.
    MemoryDto:
      type: object
      description: Memory held by the state.
      required:
      - state_dim
      - covariance_bytes
      properties:
        covariance_bytes:
          type: integer
          description: Bytes of the covariance buffer.
          minimum: 0
        state_dim:
          type: integer
          description: State dimension n.
          minimum: 0
    MotionConfig:
      type: object
      description: Motion model and noise.
      properties:
        alphas:
          type:
          - array
          - 'null'
          items:
            type: number
            format: double
          description: Thrun's α1..α4 (4 values ≥ 0), default `[0.01, 0.001, 0.001, 0.01]`.
          default:
          - 0.01
          - 0.001
          - 0.001
          - 0.01
        calibration:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/OdometryCalibrationConfig'
            description: |-
              Online odometry calibration: per robot a linear scale, an angular scale and an angular
              bias in the state. Default on in `nearest` and `jcbb` sessions, off in `known` ones.
        encoder_offset:
          type:
          - number
          - 'null'
          format: double
          description: 'Ackermann only: lateral offset of the speed encoder, left positive [m]; default 0.'
        model:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/MotionModelName'
            description: Default `velocity`.
          default: velocity
        pose_noise:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/Vec'
            description: Pose-space noise density per second, 3×3 PSD over x, y, θ; default zero.
          default:
          - - 0.0
            - 0.0
            - 0.0
          - - 0.0
            - 0.0
            - 0.0
          - - 0.0
            - 0.0
            - 0.0
        wheelbase:
          type:
          - number
          - 'null'
          format: double
          description: 'Ackermann only, required there: axle distance [m] > 0.'
      additionalProperties: false
    MotionModelName:
      type: string
      description: Kinematic model.
      enum:
      - velocity
      - odometry
      - ackermann
    ObservationDto:
      type: object
      description: One range-bearing sighting.
      required:
      - range
      - bearing
      properties:
        bearing:
          type: number
          format: double
          description: Bearing [rad] in the sensor frame, counter-clockwise.
        landmark:
          type:
          - string
          - 'null'
          description: |-
            Known mode: the landmark's name (1–128 characters; an integer is taken as its decimal
            text); a new name creates the landmark. Other modes: optional.
        range:
          type: number
          format: double
          description: Range [m] > 0.
        robot:
          type:
          - string
          - 'null'
          description: |-
            Sessions with robots: the name of another robot of the session whose marker was
            measured (then `landmark` and `signature` must be absent); updates both robots' poses.
            In a single-robot session it is refused (422 `invalid_body`).
        signature:
          type:
          - number
          - 'null'
          format: double
          description: Optional signature (label or observed value, per the session's signature mode).
      additionalProperties: false
    ObservationsRequest:
      type: object
      description: 'Body of `POST /v1/sessions/{id}/observations`: one update-only step (no motion).'
      required:
      - observations
      properties:
        observations:
          type: array
          items:
            $ref: '#/components/schemas/ObservationDto'
          description: The sightings.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: As in a step.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: As in a step.
      additionalProperties: false
    OdometryCalibrationConfig:
      type: object
      description: Online odometry calibration settings.
      properties:
        enabled:
          type:
          - boolean
          - 'null'
          description: |-
            On or off; default on in `nearest` and `jcbb` sessions, off in `known` ones (which are
            then exactly the book's EKF).
        prior_std:
          type:
          - array
          - 'null'
          items:
            type: number
            format: double
          description: |-
            Prior σ of the linear scale error, the angular scale error and the angular bias
            [rad/s; rad of steering for `ackermann`] (3 values ≥ 0; 0 pins one at 0); default
            `[0.05, 0, 0.001]`, `[0.05, 0, 0]` for `ackermann`.
        random_walk:
          type:
          - array
          - 'null'
          items:
            type: number
            format: double
          description: |-
            Their random-walk variance densities per second (3 values ≥ 0); default
            `[1e-6, 0, 1e-9]`, `[1e-6, 0, 0]` for `ackermann`.
      additionalProperties: false
    PoseDto:
      type: object
      description: A planar pose.
      properties:
        theta:
          type: number
          format: double
          description: Heading [rad], counter-clockwise from world x, default 0.
          default: 0.0
        x:
          type: number
          format: double
          description: '[m], default 0.'
          default: 0.0
        y:
          type: number
          format: double
          description: '[m], default 0.'
          default: 0.0
      additionalProperties: false
    PoseFormat:
      type: string
      description: Layout of `GET /pose`.
      enum:
      - plain
      - ros
    PoseReply:
      oneOf:
      - $ref: '#/components/schemas/PoseResponse'
        description: Default layout.
      - $ref: '#/components/schemas/RosPoseResponse'
        description: '`?format=ros`.'
      description: '`GET /pose` answers either layout.'
    PoseResponse:
      type: object
      description: The pose estimate.
      required:
      - version
      - x
      - y
      - theta
      - covariance
      properties:
        covariance:
          $ref: '#/components/schemas/Vec'
          description: 3×3 over x, y, θ.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: Stamp of the last applied step that had one.
        theta:
          type: number
          format: double
          description: '[rad].'
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
        x:
          type: number
          format: double
          description: '[m].'
        y:
          type: number
          format: double
          description: '[m].'
    Problem:
      type: object
      description: An RFC 9457 problem (`application/problem+json`).
      required:
      - type
      - title
      - status
      - detail
      - code
      properties:
        code:
          type: string
          description: Stable snake_case code to match on.
          enum:
          - bad_request
          - body_too_large
          - empty_batch
          - forbidden
          - headers_too_large
          - host_not_allowed
          - internal
          - invalid_bbox
          - invalid_body
          - invalid_config
          - invalid_covariance
          - invalid_import
          - invalid_json
          - invalid_landmark_name
          - invalid_query
          - local_area_calibration
          - local_area_multi_robot
          - local_area_smoother
          - local_area_tentative
          - local_area_unbounded_range
          - memory_budget_exceeded
          - method_not_allowed
          - missing_landmark
          - missing_signature
          - missing_stamp
          - negative_dt
          - negative_range
          - no_smoother
          - non_finite_number
          - non_finite_state
          - not_found
          - not_multi_robot
          - origin_not_allowed
          - rate_limited
          - request_timeout
          - robot_required
          - self_sighting
          - seq_gap_too_large
          - seq_out_of_order
          - session_failed
          - session_not_found
          - stamp_too_old
          - state_not_exportable
          - state_too_large
          - steering_out_of_range
          - storage_unavailable
          - too_many_landmarks
          - too_many_sessions
          - too_many_sightings
          - too_many_steps
          - unauthorized
          - unknown_landmark
          - unknown_robot
          - unsupported_export_version
          - unsupported_media_type
          - uri_too_long
          - value_out_of_range
          - wrong_control
        detail:
          type: string
          description: What went wrong in this request.
        sighting:
          type:
          - integer
          - 'null'
          description: Index of the offending sighting in that step.
          minimum: 0
        status:
          type: integer
          format: int32
          description: HTTP status.
          minimum: 0
        step:
          type:
          - integer
          - 'null'
          description: Index of the offending step in the batch.
          minimum: 0
        title:
          type: string
          description: Short summary of the problem type.
        type:
          type: string
          description: '`urn:slamd:problem:<code>`.'
    PruneConfig:
      type: object
      description: Evidence-counter pruning (Thrun §10.3.3).
      properties:
        hit:
          type:
          - number
          - 'null'
          format: double
          description: Added per sighting, default 1.
        max:
          type:
          - number
          - 'null'
          format: double
          description: Counter cap, default 10.
        miss:
          type:
          - number
          - 'null'
          format: double
          description: Subtracted per scan that should have seen it, default 1.
        threshold:
          type:
          - number
          - 'null'
          format: double
          description: Removal threshold, default −4.
      additionalProperties: false
    RejectReasonDto:
      type: string
      description: Why a sighting was rejected.
      enum:
      - outlier_gate
      - not_positive_definite
      - degenerate
      - signature_mismatch
      - map_full
      - association_budget
    RobotConfig:
      type: object
      description: |-
        One robot of a multi-robot session. `motion` and `sensor`, when given, replace the
        session-level ones for this robot (each as a whole); otherwise the robot shares them.
      required:
      - name
      properties:
        initial_covariance:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/Vec'
            description: 3×3 PSD over x, y, θ; default zero.
        initial_pose:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PoseDto'
            description: Default the origin.
        marker:
          type:
          - array
          - 'null'
          items:
            type: number
            format: double
          description: |-
            `[x, y]` in its frame of the marker other robots see (a barcode, a beacon) [m];
            default `[0, 0]`.
        motion:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/MotionConfig'
            description: Its motion model and noise; default the session's.
        name:
          type: string
          description: 'Its name in paths and labels: 1–64 of `A-Z a-z 0-9 - _ .`.'
        sensor:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SensorConfig'
            description: |-
              Its sensor (noise, mounting, range, field of view; the signature mode is the session's);
              default the session's.
      additionalProperties: false
    RobotPoseDto:
      type: object
      description: A robot's pose as the map and the pose route report it.
      required:
      - robot
      - version
      - x
      - y
      - theta
      - covariance
      - ellipse
      properties:
        accepted_seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Highest seq accepted (applied or queued).
          minimum: 0
        accepted_stamp:
          type:
          - number
          - 'null'
          format: double
          description: Newest stamp accepted.
        covariance:
          $ref: '#/components/schemas/Vec'
          description: 3×3 over x, y, θ.
        ellipse:
          $ref: '#/components/schemas/EllipseDto'
          description: 95 % ellipse of the position.
        robot:
          type: string
          description: Its name.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Highest seq applied.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: Stamp of its last applied step.
        theta:
          type: number
          format: double
          description: '[rad].'
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
        x:
          type: number
          format: double
          description: '[m].'
        y:
          type: number
          format: double
          description: '[m].'
    RobotStepsRequest:
      type: object
      description: Body of `POST /v1/sessions/{id}/robots/{robot}/steps`.
      required:
      - steps
      properties:
        flush:
          type: boolean
          description: |-
            Apply every queued step (any robot's) now, whatever the window. Steps older than the
            newest applied one are refused afterwards (`stamp_too_old`).
        steps:
          type: array
          items:
            $ref: '#/components/schemas/StepDto'
          description: |-
            Accepted whole or not at all, then queued and applied in stamp order (each needs its
            `stamp`).
      additionalProperties: false
    RobotStepsResponse:
      type: object
      description: The result of a robot's batch.
      required:
      - version
      - pose
      - steps
      - queued
      properties:
        pose:
          $ref: '#/components/schemas/PoseDto'
          description: The robot's pose after the batch (steps still queued are not in it).
        queued:
          type: integer
          description: Steps of any robot held in the reorder buffer after the batch.
          minimum: 0
        steps:
          type: array
          items:
            $ref: '#/components/schemas/StepResultDto'
          description: 'Per step, in input order: `applied` (with results), `queued` or `duplicate`.'
        version:
          type: integer
          format: int64
          description: Session version after the batch.
          minimum: 0
    RosPoint:
      type: object
      description: A ROS `geometry_msgs/Point`.
      required:
      - x
      - y
      - z
      properties:
        x:
          type: number
          format: double
          description: '[m].'
        y:
          type: number
          format: double
          description: '[m].'
        z:
          type: number
          format: double
          description: '[m], always 0.'
    RosPose:
      type: object
      description: A ROS `geometry_msgs/Pose`.
      required:
      - position
      - orientation
      properties:
        orientation:
          $ref: '#/components/schemas/RosQuaternion'
          description: Yaw-only orientation.
        position:
          $ref: '#/components/schemas/RosPoint'
          description: Position.
    RosPoseResponse:
      type: object
      description: The pose in ROS `PoseWithCovariance` layout (`?format=ros`).
      required:
      - version
      - frame_id
      - pose
      - covariance
      properties:
        covariance:
          type: array
          items:
            type: number
            format: double
          description: |-
            Row-major 6×6 over (x, y, z, roll, pitch, yaw); yaw is index 5. The planar filter does
            not estimate z, roll, pitch: their variances are [`ROS_UNESTIMATED_VARIANCE`] (1e6, the
            ROS convention for "unknown"), their cross terms 0.
        frame_id:
          type: string
          description: Always `map`.
        pose:
          $ref: '#/components/schemas/RosPose'
          description: The pose.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: Stamp of the last applied step that had one.
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    RosQuaternion:
      type: object
      description: A ROS `geometry_msgs/Quaternion`.
      required:
      - x
      - y
      - z
      - w
      properties:
        w:
          type: number
          format: double
          description: cos(θ/2).
        x:
          type: number
          format: double
          description: '0.'
        y:
          type: number
          format: double
          description: '0.'
        z:
          type: number
          format: double
          description: sin(θ/2).
    SensorConfig:
      type: object
      description: The range-bearing sensor.
      properties:
        bearing_std:
          type:
          - number
          - 'null'
          format: double
          description: σφ [rad] > 0, default 0.02.
          default: 0.02
        fov:
          type:
          - number
          - 'null'
          format: double
          description: Full field-of-view angle centred on the sensor axis, in (0, 2π]; default 2π.
          default: 6.283185307179586
        max_range:
          type:
          - number
          - 'null'
          format: double
          description: Largest range [m] > 0; absent or null means unlimited.
        offset:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PoseDto'
            description: Sensor pose in the robot frame; default the robot origin.
          default:
            theta: 0.0
            x: 0.0
            y: 0.0
        range_std:
          type:
          - number
          - 'null'
          format: double
          description: σr [m] > 0, default 0.1; with `range_std_per_m` the σ at zero range.
          default: 0.1
        range_std_per_m:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Growth of σr with range [m per m] ≥ 0: `σr(r) = range_std + range_std_per_m · r`,
            evaluated at the predicted range; default 0 (constant σr).
          default: 0.0
        signature:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SignatureConfig'
            description: 'Default `{"mode": "ignore"}`.'
          default:
            mode: ignore
            std: null
      additionalProperties: false
    SessionConfig:
      type: object
      description: |-
        Session settings: the body of `POST /v1/sessions` (every field optional) and, fully
        resolved with the defaults filled in, the `config` of a session.
      properties:
        association:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/AssociationSettings'
            description: Association and gates.
          default:
            match_gate: 0.99
            mode: known
            new_landmark_gate: 0.9999
            outlier_gate: 0.9999
        gate_consensus:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/GateConsensusSettings'
            description: |-
              The outlier gate's refusals weighed together (`{}` takes the defaults); needs
              `update: joint`; default off.
        initial_covariance:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/Vec'
            description: 3×3 PSD over x, y, θ; default zero (the start defines the map frame).
          default:
          - - 0.0
            - 0.0
            - 0.0
          - - 0.0
            - 0.0
            - 0.0
          - - 0.0
            - 0.0
            - 0.0
        initial_pose:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/PoseDto'
            description: Default the origin.
          default:
            theta: 0.0
            x: 0.0
            y: 0.0
        landmarks:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/LandmarksConfig'
            description: Landmark management and limits.
          default:
            confirm_after: 1
            initiation: provisional
            max_landmarks: 2000
            provisional_max_misses: 2
            provisional_timeout: 10
            prune: null
        linearization:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/LinearizationName'
            description: |-
              Default `current`; `first_estimate` (first-estimates Jacobians for landmarks) or
              `observability_constrained` (the OC-EKF: Jacobians at the current estimate,
              projected so that no sighting tells the world's heading). See docs/association.md.
          default: current
        local_area:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/LocalAreaSettings'
            description: The exact local-area mode for large maps (`{}` takes the defaults); default off.
        max_landmarks:
          type:
          - integer
          - 'null'
          description: Shorthand for `landmarks.max_landmarks` (request only; must agree if both are given).
          minimum: 0
        motion:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/MotionConfig'
            description: Motion model and noise.
          default:
            alphas:
            - 0.01
            - 0.001
            - 0.001
            - 0.01
            encoder_offset: null
            model: velocity
            pose_noise:
            - - 0.0
              - 0.0
              - 0.0
            - - 0.0
              - 0.0
              - 0.0
            - - 0.0
              - 0.0
              - 0.0
            wheelbase: null
        name:
          type:
          - string
          - 'null'
          description: A label for dashboards; at most 256 characters.
        reorder_window:
          type:
          - number
          - 'null'
          format: double
          description: 'Multi-robot sessions: the reorder window [s], default 0 (see docs/multi-robot.md).'
        robots:
          type:
          - array
          - 'null'
          items:
            $ref: '#/components/schemas/RobotConfig'
          description: |-
            Named robots sharing the map (a multi-robot session): each posts to
            `/v1/sessions/{id}/robots/{name}/steps`. Absent: one implicit robot, as always.
        sensor:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SensorConfig'
            description: The sensor.
          default:
            bearing_std: 0.02
            fov: 6.283185307179586
            max_range: null
            offset:
              theta: 0.0
              x: 0.0
              y: 0.0
            range_std: 0.1
            range_std_per_m: 0.0
            signature:
              mode: ignore
              std: null
        smoother:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SmootherSettings'
            description: A fixed-lag smoother of the path (per robot in a multi-robot session); default off.
        update:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/UpdateMode'
            description: Default `sequential`.
          default: sequential
      additionalProperties: false
    SessionExport:
      type: object
      description: |-
        A whole session as one self-contained document: `GET /v1/sessions/{id}/export` writes it,
        `POST /v1/sessions/import` creates a new session from it whose state is bit for bit the
        exported one (numbers are written with round-trip precision).
      required:
      - format
      - format_version
      - exported_by
      - exported_at
      - source_id
      - created_at
      - config
      - state
      properties:
        config:
          $ref: '#/components/schemas/SessionConfig'
          description: The resolved settings, exactly as `POST /v1/sessions` takes them.
        created_at:
          type: number
          format: double
          description: Creation time of the exported session [s since the Unix epoch].
        exported_at:
          type: number
          format: double
          description: Export time [s since the Unix epoch].
        exported_by:
          type: string
          description: The server that wrote it, e.g. `slamd 0.1.0`.
        format:
          type: string
          description: Always `slamd-session`.
        format_version:
          type: integer
          format: int32
          description: Layout version, 1; import refuses versions it does not know.
          minimum: 0
        owner:
          type:
          - string
          - 'null'
          description: |-
            Owner of the exported session. An import by an admin (or into a server without
            tokens) keeps it; anyone else's import belongs to the importer.
        source_id:
          type: string
          description: 'Id of the exported session (informational: import assigns a new id).'
        state:
          type: object
          description: |-
            The state after the session's last batch: `filter` (`mean`; `covariance_lower`, the
            lower triangle of P column by column, n(n+1)/2 values; `landmarks` in state order;
            `provisional`; `next_auto_id`; `stats`), `last_seq`, `last_stamp`, `version`,
            `batches`, step counters and timings, `next_index` and the kept `trajectory`.
      additionalProperties: false
    SessionInfo:
      type: object
      description: 'A session: settings, position in its stream and stats.'
      required:
      - id
      - created_at
      - version
      - config
      - stats
      properties:
        config:
          $ref: '#/components/schemas/SessionConfig'
          description: The resolved settings.
        created_at:
          type: number
          format: double
          description: Creation time [s since the Unix epoch].
        id:
          type: string
          description: Session id (a UUID).
        name:
          type:
          - string
          - 'null'
          description: Its label.
        node:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SessionNode'
            description: |-
              With several nodes over PostgreSQL: the node that holds the session. Its Foxglove
              endpoint is the one that serves it (the REST API answers on every node).
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        stats:
          $ref: '#/components/schemas/StatsResponse'
          description: Counters.
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    SessionList:
      type: object
      description: All sessions.
      required:
      - count
      - sessions
      properties:
        count:
          type: integer
          description: Number of sessions.
          minimum: 0
        failed:
          type: array
          items:
            $ref: '#/components/schemas/FailedSessionDto'
          description: |-
            Stored sessions whose data could not be recovered at start (checksum mismatch,
            missing log records, …). They are not served; `DELETE` removes their data. Omitted
            when there are none.
        recovered_short:
          type: array
          items:
            $ref: '#/components/schemas/ShortSessionDto'
          description: |-
            Sessions that came back at the last start with fewer batches than had been
            acknowledged (`os` durability: a power loss, or damage to the journal). They are
            served from where they came back. Omitted when there are none.
        sessions:
          type: array
          items:
            $ref: '#/components/schemas/SessionSummary'
          description: Oldest first.
    SessionNode:
      type: object
      description: The node that holds a session, with several nodes over PostgreSQL.
      required:
      - id
      properties:
        id:
          type: string
          description: Its `--node-id`.
        url:
          type:
          - string
          - 'null'
          description: Its `--advertise` URL, when it has one.
    SessionSummary:
      type: object
      description: A session in a listing.
      required:
      - id
      - created_at
      - version
      - steps
      - landmarks
      - provisional
      properties:
        created_at:
          type: number
          format: double
          description: Creation time [s since the Unix epoch].
        id:
          type: string
          description: Session id.
        landmarks:
          type: integer
          description: Confirmed landmarks.
          minimum: 0
        name:
          type:
          - string
          - 'null'
          description: Its label.
        node:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SessionNode'
            description: 'With several nodes over PostgreSQL: the node that holds it.'
        provisional:
          type: integer
          description: Provisional features.
          minimum: 0
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        steps:
          type: integer
          format: int64
          description: Steps applied.
          minimum: 0
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    ShortSessionDto:
      type: object
      description: A session that came back short of what was acknowledged.
      required:
      - id
      - acknowledged
      - recovered
      - batches_lost
      properties:
        acknowledged:
          type: integer
          format: int64
          description: The last batch acknowledged before the restart (batches are numbered from 1).
          minimum: 0
        batches_lost:
          type: integer
          format: int64
          description: Acknowledged batches lost.
          minimum: 0
        id:
          type: string
          description: Session id.
        name:
          type:
          - string
          - 'null'
          description: Its label.
        recovered:
          type: integer
          format: int64
          description: The last batch it came back with.
          minimum: 0
    SightingCounts:
      type: object
      description: Sightings by outcome.
      required:
      - updated
      - created
      - provisional
      - rejected
      - rejected_outlier
      - ambiguous
      - pruned
      properties:
        ambiguous:
          type: integer
          format: int64
          description: Dropped as ambiguous.
          minimum: 0
        created:
          type: integer
          format: int64
          description: Created one.
          minimum: 0
        gate_overrides:
          type:
          - integer
          - 'null'
          format: int64
          description: |-
            Of the updated, how many the outlier gate refused and the gate consensus applied (the
            robot's estimate was wrong, not the names); absent without `gate_consensus`. A filter
            that needs it often is one whose noise model its robot does not meet.
          minimum: 0
        provisional:
          type: integer
          format: int64
          description: Held provisional.
          minimum: 0
        pruned:
          type: integer
          format: int64
          description: Landmarks pruned.
          minimum: 0
        rejected:
          type: integer
          format: int64
          description: Rejected, any reason.
          minimum: 0
        rejected_outlier:
          type: integer
          format: int64
          description: Of those, by the outlier gate.
          minimum: 0
        updated:
          type: integer
          format: int64
          description: Updated a landmark.
          minimum: 0
    SightingResultDto:
      type: object
      description: The result of one sighting.
      required:
      - status
      properties:
        landmark:
          type:
          - string
          - 'null'
          description: The landmark it was applied to, created or tested against.
        nis:
          type:
          - number
          - 'null'
          format: double
          description: Normalised innovation squared, when a landmark was tested.
        reason:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/RejectReasonDto'
            description: |-
              For `rejected`; for `ambiguous`, `association_budget` when the step's association work
              budget left it undecided.
        robot:
          type:
          - string
          - 'null'
          description: 'For a robot-to-robot sighting: the robot seen.'
        status:
          $ref: '#/components/schemas/SightingStatusDto'
          description: What happened.
    SightingStatusDto:
      type: string
      description: What happened to a sighting.
      enum:
      - updated
      - created
      - provisional
      - rejected
      - ambiguous
    SignatureConfig:
      type: object
      description: Signature handling.
      properties:
        mode:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/SignatureModeName'
            description: Default `ignore`.
          default: ignore
        std:
          type:
          - number
          - 'null'
          format: double
          description: Standard deviation for `state` mode (required there, > 0).
      additionalProperties: false
    SignatureModeName:
      type: string
      description: What signatures mean.
      enum:
      - ignore
      - label
      - state
    SmootherSettings:
      type: object
      description: |-
        A fixed-lag smoother: the robot's last keyframe poses kept in the state as stochastic
        clones, so later sightings correct the recent past (`GET …/trajectory?smoothed=true`).
        Each clone adds 3 components to the state, so updates cost more by the square of the
        grown state; the filtered pose is the same as without.
      required:
      - lag_s
      properties:
        keyframe_every_s:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Control time between keyframes [s], default 1; between keyframes the path follows
            the filter's own relative motion.
        lag_s:
          type: number
          format: double
          description: |-
            How far back sightings still correct the path [s]: `ceil(lag_s / keyframe_every_s)`
            keyframes are kept, at most 256 (the resolved value is that count × `keyframe_every_s`).
      additionalProperties: false
    SseFrame:
      type: object
      description: |-
        One event as framed on the stream (the item layout OpenAPI 3.2 gives `text/event-stream`):
        each event's fields, not its decoded payload.
      required:
      - event
      - data
      properties:
        data:
          type: string
          description: 'Of a `batch`: a JSON `BatchEventDto`.'
        event:
          type: string
          description: '`batch`, `gap` (events were missed: re-read the map) or `deleted` (the stream ends).'
        id:
          type:
          - string
          - 'null'
          description: 'Of a `batch`: the session version after it; send it back as `Last-Event-ID` to resume.'
    StateResponse:
      type: object
      description: The full state.
      required:
      - version
      - labels
      - mean
      - covariance
      properties:
        covariance:
          $ref: '#/components/schemas/Vec'
          description: The covariance, row-major.
        labels:
          type: array
          items:
            type: string
          description: Component labels (`<id>.s` for estimated signatures).
        mean:
          type: array
          items:
            type: number
            format: double
          description: The mean.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    StatsResponse:
      type: object
      description: Counters, NIS and timings of a session.
      required:
      - version
      - batches
      - steps_applied
      - steps_duplicate
      - sightings
      - nis_count
      - timings
      - memory
      - landmarks
      - provisional
      properties:
        batches:
          type: integer
          format: int64
          description: Batches accepted.
          minimum: 0
        landmarks:
          type: integer
          description: Confirmed landmarks.
          minimum: 0
        memory:
          $ref: '#/components/schemas/MemoryDto'
          description: State size.
        nis_count:
          type: integer
          format: int64
          description: NIS values averaged.
          minimum: 0
        nis_mean:
          type:
          - number
          - 'null'
          format: double
          description: Mean NIS of applied sightings (≈ 2 for a consistent filter); null before any.
        provisional:
          type: integer
          description: Provisional features.
          minimum: 0
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        sightings:
          $ref: '#/components/schemas/SightingCounts'
          description: Sightings by outcome.
        steps_applied:
          type: integer
          format: int64
          description: Steps applied.
          minimum: 0
        steps_duplicate:
          type: integer
          format: int64
          description: Steps skipped as duplicates.
          minimum: 0
        timings:
          $ref: '#/components/schemas/Timings'
          description: Filter time.
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    StepDto:
      type: object
      description: |-
        One step: predict with `control` (if any), then apply `observations`. The one step type
        of every route: a single-robot session's steps are those of its one robot (a fleet of one).
      properties:
        control:
          oneOf:
          - type: 'null'
          - $ref: '#/components/schemas/ControlDto'
            description: The motion since the (robot's) previous step.
        observations:
          type: array
          items:
            $ref: '#/components/schemas/ObservationDto'
          description: Sightings after the motion; landmark ones are applied first, then robot ones.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: |-
            Retry key: a step whose seq was applied before is a `duplicate` and is not applied
            again; one at or below the last applied seq that was never applied refuses the batch
            (409 `seq_out_of_order`), and one more than the server's `--max-seq-gap` above it
            (422 `seq_gap_too_large`). Steps without seq always apply. With robots, seqs count per
            robot, and a step whose seq is not above its robot's last accepted one is a `duplicate`.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: |-
            Client time stamp [s], stored with the trajectory. Required for the steps of a
            session with robots: they are applied in stamp order.
      additionalProperties: false
    StepResultDto:
      type: object
      description: The result of one step.
      required:
      - status
      - pose
      - observations
      properties:
        observations:
          type: array
          items:
            $ref: '#/components/schemas/SightingResultDto'
          description: One result per sighting, in input order (empty for a duplicate).
        pose:
          $ref: '#/components/schemas/PoseDto'
          description: Pose after the step.
        pruned:
          type: array
          items:
            type: string
          description: Landmarks pruned by this step.
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: The step's seq, echoed.
          minimum: 0
        status:
          $ref: '#/components/schemas/StepStatusDto'
          description: Applied or duplicate.
    StepStatusDto:
      type: string
      description: Applied or skipped.
      enum:
      - applied
      - duplicate
      - queued
    StepsRequest:
      type: object
      description: Body of `POST /v1/sessions/{id}/steps`.
      required:
      - steps
      properties:
        steps:
          type: array
          items:
            $ref: '#/components/schemas/StepDto'
          description: Applied in order, whole or not at all.
      additionalProperties: false
    StepsResponse:
      type: object
      description: The result of a batch.
      required:
      - version
      - pose
      - steps
      properties:
        pose:
          $ref: '#/components/schemas/PoseDto'
          description: Pose after the batch (the posting robot's in a multi-robot session).
        queued:
          type:
          - integer
          - 'null'
          description: 'Multi-robot sessions: steps (any robot''s) held in the reorder buffer after the batch.'
          minimum: 0
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: Last applied seq.
          minimum: 0
        steps:
          type: array
          items:
            $ref: '#/components/schemas/StepResultDto'
          description: Per step, in input order.
        version:
          type: integer
          format: int64
          description: Session version after the batch.
          minimum: 0
    StoreHealthDto:
      type: object
      description: A node's view of the shared store, in `/healthz`.
      required:
      - reachable
      - owned
      properties:
        draining:
          type: boolean
          description: |-
            Whether the node is draining (`POST /v1/admin/drain`, SIGTERM): it creates no
            sessions and hands its own to the other nodes.
        node:
          type:
          - string
          - 'null'
          description: This node's `--node-id`.
        owned:
          type: integer
          description: Sessions this node holds the lease of.
          minimum: 0
        reachable:
          type: boolean
          description: Whether the last operation on the store reached it.
    Timings:
      type: object
      description: Time spent in the filter.
      required:
      - apply_mean_us
      - apply_max_us
      - apply_total_ms
      properties:
        apply_max_us:
          type: number
          format: double
          description: Longest single step [µs].
        apply_mean_us:
          type: number
          format: double
          description: Mean per applied step [µs].
        apply_total_ms:
          type: number
          format: double
          description: Total [ms].
    TrajectoryFormat:
      type: string
      description: The layout of `GET /trajectory`.
      enum:
      - json
      - tum
    TrajectoryPointDto:
      type: object
      description: One pose of the trajectory.
      required:
      - index
      - x
      - y
      - theta
      properties:
        index:
          type: integer
          format: int64
          description: 0 for the initial pose, then one per applied step; pass as `since` to page.
          minimum: 0
        seq:
          type:
          - integer
          - 'null'
          format: int64
          description: The step's seq.
          minimum: 0
        stamp:
          type:
          - number
          - 'null'
          format: double
          description: The step's stamp.
        theta:
          type: number
          format: double
          description: '[rad].'
        x:
          type: number
          format: double
          description: '[m].'
        y:
          type: number
          format: double
          description: '[m].'
    TrajectoryResponse:
      type: object
      description: The pose history (filtered estimates, as they were after each step).
      required:
      - version
      - poses
      properties:
        poses:
          type: array
          items:
            $ref: '#/components/schemas/TrajectoryPointDto'
          description: Oldest first.
        version:
          type: integer
          format: int64
          description: Session version.
          minimum: 0
    UpdateMode:
      type: string
      description: Update order.
      enum:
      - sequential
      - joint
      - iterated
    Vec:
      type: array
      items:
        type: array
        items:
          type: number
          format: double
  securitySchemes:
    access_token:
      type: apiKey
      in: query
      name: access_token
      description: The bearer token as a query parameter, GET only (EventSource cannot set headers)
    bearer:
      type: http
      scheme: bearer
tags:
- name: sessions
  description: Session lifecycle
- name: steps
  description: Feeding a session
- name: read
  description: Reading estimates (ETag / If-None-Match)
- name: ops
  description: Health and metrics
