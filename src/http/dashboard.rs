//! The live dashboard: a static page, its script and its style sheet, embedded in the binary
//! (no build step, no external resources; it works offline). Everything it shows it reads
//! from the public API: `GET /v1/sessions`, the map, pose, trajectory and stats of a session
//! (with `If-None-Match`), and `GET /v1/sessions/{id}/events` (falling back to polling).
//!
//! - `GET /` — the page
//! - `GET /dashboard/app.js`, `GET /dashboard/style.css` — its assets
//!
//! Every response carries `Cache-Control: no-cache` (a new server version is picked up on the
//! next load) and a content-security policy allowing only same-origin resources.
//!
//! This module depends on nothing else in the crate, so the router can merge it in whatever
//! state it is typed over.

use axum::http::{header, HeaderName, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

/// The page.
pub const INDEX_HTML: &str = include_str!("../../assets/dashboard/index.html");
/// The script.
pub const APP_JS: &str = include_str!("../../assets/dashboard/app.js");
/// The style sheet.
pub const STYLE_CSS: &str = include_str!("../../assets/dashboard/style.css");

/// Same-origin only, no inline scripts or styles; `data:` for the empty favicon.
const CSP: &str = "default-src 'self'; img-src 'self' data:; style-src 'self'; \
                   script-src 'self'; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'";

fn asset(content_type: &'static str, body: &'static str) -> Response {
    let headers: [(HeaderName, HeaderValue); 4] = [
        (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        (
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ),
        (
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ),
    ];
    (headers, body).into_response()
}

async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

async fn app_js() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

async fn style_css() -> Response {
    asset("text/css; charset=utf-8", STYLE_CSS)
}

/// Whether `path` is one of the dashboard's routes (they hold no data: no token needed).
pub fn is_asset(path: &str) -> bool {
    matches!(path, "/" | "/dashboard/app.js" | "/dashboard/style.css")
}

/// The dashboard's routes, for any router state: `GET /`, `GET /dashboard/app.js`,
/// `GET /dashboard/style.css`.
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/dashboard/app.js", get(app_js))
        .route("/dashboard/style.css", get(style_css))
}
