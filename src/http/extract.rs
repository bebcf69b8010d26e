//! Extractors whose rejections are [`ApiError`]s, so a bad body or query gets the same
//! problem+json as every other error instead of axum's plain-text default.

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Query, Request};
use axum::http::{request::Parts, StatusCode};
use serde::de::DeserializeOwned;

use super::error::ApiError;

/// A JSON body. Syntax errors are 400 `invalid_json`; well-formed JSON of the wrong shape is
/// 422 `invalid_body`; numbers that overflow to ±∞ (`1e999`) or `NaN`/`Infinity` tokens are
/// 422 `non_finite_number`; an oversized body is 413 `body_too_large`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = body_bytes(req, state).await?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// The raw body of a JSON request, with the size limit mapped to 413. The content type is
/// not checked: robots and `curl -d` (form-urlencoded by default) often send the wrong one,
/// and a body that is not JSON fails parsing with `invalid_json` anyway.
async fn body_bytes<S: Send + Sync>(req: Request, state: &S) -> Result<Bytes, ApiError> {
    Bytes::from_request(req, state).await.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::from_status(StatusCode::PAYLOAD_TOO_LARGE)
        } else {
            ApiError::new(StatusCode::BAD_REQUEST, "invalid_body", r.body_text())
        }
    })
}

/// Parses a JSON document, classifying failures as described on [`ApiJson`]. A failure's
/// message starts with where it is (`motion.pose_noise[0][1]: invalid type: …`).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(bytes).map_err(|e| classify(bytes, &e, path_of::<T>(bytes)))
}

/// Where parsing `bytes` as `T` fails, by parsing it again keeping track (only for a body
/// that already failed: the tracking costs on the hot path); `None` at the top level.
fn path_of<T: DeserializeOwned>(bytes: &[u8]) -> Option<String> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let e = serde_path_to_error::deserialize::<_, T>(&mut de).err()?;
    let path = e.path().to_string();
    (path != ".").then_some(path)
}

fn classify(bytes: &[u8], e: &serde_json::Error, path: Option<String>) -> ApiError {
    let msg = match path {
        Some(p) => format!("{p}: {e}"),
        None => e.to_string(),
    };
    if e.to_string().starts_with("number out of range") || non_finite_token_at(bytes, e) {
        return ApiError::non_finite(format!(
            "numbers must be finite (NaN, Infinity and overflowing literals are refused): {msg}"
        ));
    }
    match e.classify() {
        serde_json::error::Category::Data => {
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_body", msg)
        }
        _ => ApiError::new(StatusCode::BAD_REQUEST, "invalid_json", msg),
    }
}

/// Whether the syntax error sits on a `NaN` / `Infinity` / `-Infinity` token.
fn non_finite_token_at(bytes: &[u8], e: &serde_json::Error) -> bool {
    if e.line() == 0 {
        return false;
    }
    let Some(line) = bytes.split(|b| *b == b'\n').nth(e.line() - 1) else {
        return false;
    };
    // serde_json reports the column of the offending character (1-based); look a little
    // around it since the token may start just before (one byte of look-back plus the longest
    // token, `Infinity`: 9 bytes).
    let col = e.column().saturating_sub(1);
    let from = col.saturating_sub(1);
    let rest = line.get(from..).unwrap_or_default();
    let rest = rest.strip_prefix(b"-").unwrap_or(rest);
    let rest = rest.strip_prefix(b"+").unwrap_or(rest);
    let rest: Vec<u8> = rest.iter().take(9).copied().collect();
    [&b"NaN"[..], b"nan", b"Infinity", b"inf"]
        .iter()
        .any(|t| rest.starts_with(t) || rest.get(1..).is_some_and(|r| r.starts_with(t)))
}

/// A query string, rejected as 400 `invalid_query`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(q)| ApiQuery(q))
            .map_err(|r| ApiError::invalid_query(r.body_text()))
    }
}

/// The query of a route that takes no parameters: any one is 400 `invalid_query`, as an
/// unknown one is on routes that take some (a typo is reported, not ignored). A token in
/// `?access_token=` is taken off the URI before this runs.
#[derive(Debug, Clone, Copy, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoQuery {}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct X {
        a: f64,
    }

    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct Outer {
        name: String,
        items: Vec<X>,
    }

    #[test]
    fn a_failure_names_where_it_is() {
        let e =
            parse_json::<Outer>(br#"{"name": "n", "items": [{"a": 1}, {"a": null}]}"#).unwrap_err();
        assert_eq!(e.code, "invalid_body");
        assert!(
            e.detail.starts_with("items[1].a: invalid type: null"),
            "{}",
            e.detail
        );
        let e = parse_json::<Outer>(br#"{"name": "n", "items": [{"a": NaN}]}"#).unwrap_err();
        assert_eq!(e.code, "non_finite_number");
        assert!(e.detail.contains("items[0].a: "), "{}", e.detail);
        // At the top level there is no place to name.
        let e = parse_json::<Outer>(b"1").unwrap_err();
        assert!(
            e.detail.starts_with("invalid type: integer"),
            "{}",
            e.detail
        );
        let e = parse_json::<Outer>(br#"{"name": "n"}"#).unwrap_err();
        assert!(
            e.detail.starts_with("missing field `items`"),
            "{}",
            e.detail
        );
    }

    #[test]
    fn classifies_json_failures() {
        assert_eq!(
            parse_json::<X>(br#"{"a": 1e999}"#).unwrap_err().code,
            "non_finite_number"
        );
        assert_eq!(
            parse_json::<X>(br#"{"a": -1e400}"#).unwrap_err().code,
            "non_finite_number"
        );
        assert_eq!(
            parse_json::<X>(br#"{"a": NaN}"#).unwrap_err().code,
            "non_finite_number"
        );
        assert_eq!(
            parse_json::<X>(br#"{"a": -Infinity}"#).unwrap_err().code,
            "non_finite_number"
        );
        // Unsigned, the token starts a byte after the look-back (with or without a space).
        for body in [
            &br#"{"a": Infinity}"#[..],
            br#"{"a":Infinity}"#,
            br#"{"a":NaN}"#,
        ] {
            assert_eq!(
                parse_json::<X>(body).unwrap_err().code,
                "non_finite_number",
                "{}",
                String::from_utf8_lossy(body)
            );
        }
        assert_eq!(
            parse_json::<X>(br#"{"a": "x"}"#).unwrap_err().code,
            "invalid_body"
        );
        let e = parse_json::<X>(br#"{"a": 1"#).unwrap_err();
        assert_eq!((e.code, e.status.as_u16()), ("invalid_json", 400));
        assert_eq!(
            parse_json::<X>(br#"{"a": nul}"#).unwrap_err().code,
            "invalid_json"
        );
        assert_eq!(parse_json::<X>(br#"{"a": 1.5}"#).unwrap().a, 1.5);
    }
}

/// A JSON body that may be empty: an empty body means `T::default()` (so `POST /v1/sessions`
/// with no body creates a session with every default).
#[derive(Debug, Clone, Copy, Default)]
pub struct ApiJsonOrDefault<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Default> FromRequest<S> for ApiJsonOrDefault<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = body_bytes(req, state).await?;
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return Ok(ApiJsonOrDefault(T::default()));
        }
        parse_json(&bytes).map(ApiJsonOrDefault)
    }
}
