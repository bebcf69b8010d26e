//! Weak ETags from session versions, and `If-None-Match` → 304, so polling dashboards cost a
//! header comparison instead of a serialisation.

use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use super::finite::FiniteJson;

/// The weak tag for a version string.
pub fn tag(version: impl std::fmt::Display) -> String {
    format!("W/\"{version}\"")
}

/// Whether `If-None-Match` matches `etag` (weak comparison, lists and `*` honoured).
pub fn matches(headers: &HeaderMap, etag: &str) -> bool {
    let opaque = |t: &str| t.trim().trim_start_matches("W/").to_string();
    let want = opaque(etag);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| t.trim() == "*" || opaque(t) == want)
}

/// 304 when the client already has `etag`, else `body()` as JSON (checked finite, see
/// [`super::finite`]); both carry the ETag.
pub fn cached<T: Serialize>(
    headers: &HeaderMap,
    etag: String,
    body: impl FnOnce() -> T,
) -> Response {
    let mut res = if matches(headers, &etag) {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        FiniteJson(body()).into_response()
    };
    if let Ok(v) = HeaderValue::from_str(&etag) {
        res.headers_mut().insert(header::ETAG, v);
    }
    // Let caches store the body but revalidate every time.
    res.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    res
}
