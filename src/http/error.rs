//! One error type for the whole API, rendered as `application/problem+json` with a stable
//! snake_case `code`. Every refusal passes through here exactly once; 5xx details are logged
//! and hidden from the client.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::dto::Problem;
use crate::sessions::{SessionError, StoreError};
use crate::slam::{InputError, MotionError};

/// The problem+json media type.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// Longest `detail` sent, in characters. A detail may quote the request (an unknown field's
/// name, a bad `Host`), and a request can be megabytes: a longer one keeps its start and its
/// end (where serde lists what was expected) around a marker saying how much was cut.
pub const MAX_DETAIL_CHARS: usize = 1024;

/// `detail` cut to [`MAX_DETAIL_CHARS`], see there.
fn capped(detail: &str) -> String {
    let n = detail.chars().count();
    if n <= MAX_DETAIL_CHARS {
        return detail.to_string();
    }
    // The tail keeps serde's whole "expected …" list where it fits in the budget's
    // remaining three eighths (a body's list of top-level fields grows with the settings).
    let head = MAX_DETAIL_CHARS * 5 / 8;
    let expected = detail
        .rfind(", expected")
        .map(|at| detail[at..].chars().count() - 2);
    let tail = match expected {
        Some(t) if t <= MAX_DETAIL_CHARS - head => t,
        _ => MAX_DETAIL_CHARS / 4,
    };
    let cut = n - head - tail;
    let start: String = detail.chars().take(head).collect();
    let end: String = detail.chars().skip(n - tail).collect();
    format!("{start} …[{cut} characters cut]… {end}")
}

/// Every `code` the API answers with, sorted: the contract lists exactly these (the `Problem`
/// schema's `code` enum in `api/openapi.yaml`), and [`ApiError::new`] refuses any other in
/// debug builds, so a new code cannot reach a client before it is listed here.
pub const CODES: &[&str] = &[
    "bad_request",
    "body_too_large",
    "empty_batch",
    "forbidden",
    "headers_too_large",
    "host_not_allowed",
    "internal",
    "invalid_bbox",
    "invalid_body",
    "invalid_config",
    "invalid_covariance",
    "invalid_import",
    "invalid_json",
    "invalid_landmark_name",
    "invalid_query",
    "local_area_calibration",
    "local_area_multi_robot",
    "local_area_smoother",
    "local_area_tentative",
    "local_area_unbounded_range",
    "memory_budget_exceeded",
    "method_not_allowed",
    "missing_landmark",
    "missing_signature",
    "missing_stamp",
    "negative_dt",
    "negative_range",
    "no_smoother",
    "non_finite_number",
    "non_finite_state",
    "not_found",
    "not_multi_robot",
    "origin_not_allowed",
    "rate_limited",
    "request_timeout",
    "robot_required",
    "self_sighting",
    "seq_gap_too_large",
    "seq_out_of_order",
    "session_failed",
    "session_not_found",
    "stamp_too_old",
    "state_not_exportable",
    "state_too_large",
    "steering_out_of_range",
    "storage_unavailable",
    "too_many_landmarks",
    "too_many_sessions",
    "too_many_sightings",
    "too_many_steps",
    "unauthorized",
    "unknown_landmark",
    "unknown_robot",
    "unsupported_export_version",
    "unsupported_media_type",
    "uri_too_long",
    "value_out_of_range",
    "wrong_control",
];

/// An API error: status, stable code and a human detail.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable code clients match on.
    pub code: &'static str,
    /// What went wrong.
    pub detail: String,
    /// Offending step in a batch.
    pub step: Option<usize>,
    /// Offending sighting in that step.
    pub sighting: Option<usize>,
}

impl ApiError {
    /// An error with a status, code and detail.
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> Self {
        debug_assert!(
            CODES.binary_search(&code).is_ok(),
            "problem code {code:?} is not in http::error::CODES"
        );
        Self {
            status,
            code,
            detail: detail.into(),
            step: None,
            sighting: None,
        }
    }

    /// Locates the error at sighting `k` of its step.
    pub fn at_sighting(mut self, k: usize) -> Self {
        self.sighting = Some(k);
        self
    }

    /// Locates the error at step `i` of a batch.
    pub fn at_step(mut self, i: usize) -> Self {
        self.step = Some(i);
        if !self.detail.starts_with("step ") {
            self.detail = format!("step {i}: {}", self.detail);
        }
        self
    }

    pub(crate) fn unprocessable(code: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, code, detail)
    }

    /// A setting out of its domain.
    pub fn invalid_config(detail: impl Into<String>) -> Self {
        Self::unprocessable("invalid_config", detail)
    }

    /// A covariance of the wrong shape, asymmetric or not PSD.
    pub fn invalid_covariance(detail: impl Into<String>) -> Self {
        Self::unprocessable("invalid_covariance", detail)
    }

    /// A control that does not fit the session's model.
    pub fn wrong_control(detail: impl Into<String>) -> Self {
        Self::unprocessable("wrong_control", detail)
    }

    /// A NaN or infinite number.
    pub fn non_finite(detail: impl Into<String>) -> Self {
        Self::unprocessable("non_finite_number", detail)
    }

    /// A bad query string.
    pub fn invalid_query(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_query", detail)
    }

    /// The generic error for a bare status produced by the framework or a middleware.
    pub fn from_status(status: StatusCode) -> Self {
        let (code, detail) = match status {
            StatusCode::NOT_FOUND => ("not_found", "no such route"),
            StatusCode::METHOD_NOT_ALLOWED => {
                ("method_not_allowed", "method not allowed on this route")
            }
            StatusCode::PAYLOAD_TOO_LARGE => {
                ("body_too_large", "the request body exceeds the limit")
            }
            StatusCode::REQUEST_TIMEOUT => ("request_timeout", "the request took too long"),
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE => (
                "headers_too_large",
                "the request line and headers exceed the server's limit (about 400 KB)",
            ),
            StatusCode::URI_TOO_LONG => ("uri_too_long", "the request URI is too long"),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => {
                ("unsupported_media_type", "send application/json")
            }
            s if s.is_server_error() => ("internal", "internal error"),
            _ => ("bad_request", "the request could not be processed"),
        };
        Self::new(status, code, detail)
    }

    /// The problem document.
    pub fn problem(&self) -> Problem {
        Problem {
            kind: format!("urn:slamd:problem:{}", self.code),
            title: self
                .status
                .canonical_reason()
                .unwrap_or("Error")
                .to_string(),
            status: self.status.as_u16(),
            detail: capped(&self.detail),
            code: self.code.to_string(),
            step: self.step,
            sighting: self.sighting,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(mut self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(code = self.code, detail = %self.detail, "internal error");
            self.detail = "internal error; see the server log".into();
        }
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut res = (self.status, body).into_response();
        res.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        res
    }
}

fn input(step: usize, e: &InputError) -> ApiError {
    let (code, sighting) = match e {
        InputError::Motion(MotionError::WrongControl { .. }) => ("wrong_control", None),
        InputError::Motion(MotionError::NonFinite) => ("non_finite_number", None),
        InputError::Motion(MotionError::NegativeDt(_)) => ("negative_dt", None),
        InputError::Motion(MotionError::OutOfRange) => ("value_out_of_range", None),
        InputError::OutOfRange { index } => ("value_out_of_range", Some(*index)),
        InputError::Motion(MotionError::SteeringOutOfRange(_)) => ("steering_out_of_range", None),
        InputError::NonFinite { index } => ("non_finite_number", Some(*index)),
        InputError::NonPositiveRange { index, .. } => ("negative_range", Some(*index)),
        InputError::MissingLandmark { index } => ("missing_landmark", Some(*index)),
        InputError::BadLandmarkName { index } => ("invalid_landmark_name", Some(*index)),
        InputError::MissingSignature { index } => ("missing_signature", Some(*index)),
        InputError::TooManyLandmarks { .. } => ("too_many_landmarks", None),
        InputError::BadRobot { .. } => ("unknown_robot", None),
    };
    let mut err = ApiError::unprocessable(code, e.to_string()).at_step(step);
    err.sighting = sighting;
    err
}

impl From<SessionError> for ApiError {
    fn from(e: SessionError) -> Self {
        use crate::sessions::SpecError;
        let detail = e.to_string();
        match &e {
            SessionError::NotFound(_) => {
                Self::new(StatusCode::NOT_FOUND, "session_not_found", detail)
            }
            SessionError::TooManySessions { .. }
            | SessionError::TooManyOwnerSessions { .. }
            | SessionError::Storage(StoreError::OwnerQuota { .. }) => {
                Self::new(StatusCode::TOO_MANY_REQUESTS, "too_many_sessions", detail)
            }
            SessionError::Spec(SpecError::InvalidConfig(_)) => Self::invalid_config(detail),
            SessionError::Spec(SpecError::InvalidCovariance(_)) => Self::invalid_covariance(detail),
            SessionError::Spec(SpecError::Unsupported { code, .. }) => {
                Self::unprocessable(code, detail)
            }
            SessionError::TooManySteps { .. } => Self::unprocessable("too_many_steps", detail),
            SessionError::EmptyBatch => Self::unprocessable("empty_batch", detail),
            SessionError::TooManySightings { step, .. } => {
                Self::unprocessable("too_many_sightings", detail).at_step(*step)
            }
            SessionError::NonFiniteStamp { step } => Self::non_finite(detail).at_step(*step),
            SessionError::Step { step, error } => input(*step, error),
            SessionError::TooManyLandmarks { .. } => {
                Self::unprocessable("too_many_landmarks", detail)
            }
            SessionError::MissingStamp { step } => {
                Self::unprocessable("missing_stamp", detail).at_step(*step)
            }
            SessionError::StampTooOld { step, .. } => {
                Self::new(StatusCode::CONFLICT, "stamp_too_old", detail).at_step(*step)
            }
            SessionError::SeqOutOfOrder { step, .. } => {
                Self::new(StatusCode::CONFLICT, "seq_out_of_order", detail).at_step(*step)
            }
            SessionError::SeqGapTooLarge { step, .. } => {
                Self::unprocessable("seq_gap_too_large", detail).at_step(*step)
            }
            SessionError::UnknownRobot(_) => {
                Self::new(StatusCode::NOT_FOUND, "unknown_robot", detail)
            }
            SessionError::NoSmoother => Self::new(StatusCode::CONFLICT, "no_smoother", detail),
            SessionError::NotMultiRobot => {
                Self::new(StatusCode::CONFLICT, "not_multi_robot", detail)
            }
            SessionError::RobotRequired => Self::new(
                StatusCode::CONFLICT,
                "robot_required",
                format!("{detail}: post to /v1/sessions/{{id}}/robots/{{robot}}/steps"),
            ),
            SessionError::MemoryBudgetExceeded { .. } => {
                Self::unprocessable("memory_budget_exceeded", detail)
            }
            SessionError::NonFiniteState => Self::unprocessable("non_finite_state", detail),
            SessionError::UnknownLandmark(_) => {
                Self::new(StatusCode::NOT_FOUND, "unknown_landmark", detail)
            }
            SessionError::StateTooLarge { .. } => Self::unprocessable("state_too_large", detail),
            SessionError::TimedOut => {
                Self::new(StatusCode::REQUEST_TIMEOUT, "request_timeout", detail)
            }
            SessionError::Poisoned | SessionError::Internal(_) => {
                Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
            }
            SessionError::Storage(_) => Self::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "storage_unavailable",
                detail,
            ),
            SessionError::Failed { .. } => {
                Self::new(StatusCode::CONFLICT, "session_failed", detail)
            }
            SessionError::InvalidImport(_) => Self::unprocessable("invalid_import", detail),
            SessionError::NotExportable(_) => {
                Self::new(StatusCode::CONFLICT, "state_not_exportable", detail)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_sorted_unique_snake_case() {
        assert!(CODES.windows(2).all(|w| w[0] < w[1]));
        assert!(CODES
            .iter()
            .all(|c| c.chars().all(|ch| ch.is_ascii_lowercase() || ch == '_')));
    }

    #[test]
    fn the_robot_route_is_named_by_the_http_layer() {
        let e = ApiError::from(SessionError::RobotRequired);
        assert_eq!((e.status, e.code), (StatusCode::CONFLICT, "robot_required"));
        assert!(e.detail.ends_with("/v1/sessions/{id}/robots/{robot}/steps"));
    }

    #[test]
    fn long_details_keep_their_ends() {
        assert_eq!(capped("short"), "short");
        let long = format!(
            "unknown field `{}`, expected one of `a`, `b`",
            "é".repeat(1 << 20)
        );
        let c = capped(&long);
        assert!(c.chars().count() < MAX_DETAIL_CHARS + 40, "{}", c.len());
        assert!(c.starts_with("unknown field `éé") && c.ends_with("expected one of `a`, `b`"));
        assert!(c.contains("characters cut"));
        // A list of expected fields longer than a quarter of the budget is kept whole.
        let fields: Vec<String> = (0..30).map(|k| format!("`field_{k}`")).collect();
        let list = format!("expected one of {}", fields.join(", "));
        assert!(list.chars().count() > MAX_DETAIL_CHARS / 4);
        let c = capped(&format!("unknown field `{}`, {list}", "F".repeat(1 << 20)));
        assert!(c.chars().count() <= MAX_DETAIL_CHARS + 40);
        assert!(c.ends_with(&format!("… {list}")), "{c}");
    }
}
