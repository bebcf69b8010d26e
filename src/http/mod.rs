//! REST API v1: translation between HTTP/JSON and [`crate::sessions`].
//!
//! - [`auth`]: bearer tokens, roles, owners and the per-token rate limit.
//! - [`dto`]: wire types (serde + OpenAPI schemas) and their conversions.
//! - [`export`]: the export document, a versioned wire type of its own.
//! - [`error`]: [`ApiError`], the one error type, rendered as problem+json.
//! - [`extract`]: JSON and query extractors whose rejections are [`ApiError`]s.
//! - [`handlers`]: one short function per route.
//! - [`interop`]: the MCAP export and the TUM trajectory (files of [`crate::interop`]).
//! - [`sessions_dto`]: session info and listings, health, SSE events, the problem body.
//! - [`spec`]: the wire form of a session's settings and its one translation to the domain.
//! - [`robots`]: multi-robot sessions' wire types and per-robot routes.
//! - [`stream`]: Server-Sent Events.
//! - [`etag`]: weak ETags and 304s.
//! - [`deadline`]: the request timeout, which never cuts short an admitted batch.
//! - [`metrics`]: request metrics and the Prometheus exposition.
//! - [`policy`]: the `Host` and `Origin` rules and CORS (DNS rebinding, cross-origin writes).
//! - [`conn`]: `Connection: close` after a request body left unread; problem+json for heads
//!   hyper cannot parse.
//! - [`openapi`]: the generated OpenAPI document.
pub mod auth;
pub mod conn;
pub mod dashboard;
pub mod deadline;
pub mod dto;
pub mod error;
pub mod etag;
pub mod export;
pub mod extract;
pub mod finite;
pub mod handlers;
pub mod interop;
pub mod metrics;
pub mod openapi;
pub mod policy;
pub mod reads_dto;
pub mod robots;
pub mod sessions_dto;
pub mod spec;
pub mod stream;

use std::sync::Arc;
use std::time::Duration;

use axum::extract::DefaultBodyLimit;
use axum::http::{header, HeaderValue};
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use tokio::sync::watch;
use tower::ServiceBuilder;
use tower_http::compression::CompressionLayer;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::trace::TraceLayer;

pub use error::ApiError;
use metrics::HttpMetrics;

use crate::sessions::Registry;

/// HTTP-level settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HttpSettings {
    /// Largest request body \[bytes\]; larger ones get 413 `body_too_large`.
    pub max_body_bytes: usize,
    /// Time a request may take until its response starts (SSE streams are not cut), except
    /// that an admitted batch is answered when done (see [`deadline`]).
    pub request_timeout: Duration,
}

impl Default for HttpSettings {
    fn default() -> Self {
        Self {
            max_body_bytes: 16 * 1024 * 1024,
            request_timeout: Duration::from_secs(30),
        }
    }
}

/// What handlers share.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The sessions.
    pub registry: Arc<Registry>,
    /// Request metrics.
    pub metrics: Arc<HttpMetrics>,
    /// Limits and timeouts.
    pub settings: HttpSettings,
    /// Set to `true` on shutdown; SSE streams end on it. Held here so it outlives every
    /// stream even when no server owns it (router-only tests).
    pub shutdown: Arc<watch::Sender<bool>>,
    /// Tokens and rate limit; the default is open and unlimited.
    pub access: auth::Access,
    /// Origins whose pages may call the API (CORS); the default is none.
    pub cors_origins: policy::CorsOrigins,
    /// The other nodes, with a shared store: requests for their sessions are forwarded
    /// ([`crate::cluster`]). `None`: every session is this node's.
    pub cluster: Option<Arc<crate::cluster::Cluster>>,
}

impl AppState {
    /// State over a registry.
    pub fn new(registry: Arc<Registry>, settings: HttpSettings) -> Self {
        Self {
            registry,
            metrics: Arc::default(),
            settings,
            shutdown: Arc::new(watch::channel(false).0),
            access: auth::Access::default(),
            cors_origins: policy::CorsOrigins::default(),
            cluster: None,
        }
    }

    /// The same state forwarding requests for other nodes' sessions to them (a shared store).
    pub fn with_cluster(mut self, cluster: Option<crate::cluster::Cluster>) -> Self {
        self.cluster = cluster.map(Arc::new);
        self
    }

    /// The same state with these tokens and rate limit.
    pub fn with_access(mut self, access: auth::Access) -> Self {
        self.access = access;
        self
    }

    /// The same state answering CORS requests from these origins' pages.
    pub fn with_cors_origins(mut self, origins: policy::CorsOrigins) -> Self {
        self.cors_origins = origins;
        self
    }

    /// Ends open event streams (graceful shutdown would otherwise wait for them).
    pub fn begin_shutdown(&self) {
        self.shutdown.send_replace(true);
    }
}

/// Turns any bare error status (from axum's defaults or a tower layer: 405, 408, 413, …) into
/// problem+json, so no client ever sees a plain-text error. (A refusal that left the body
/// unread also says `Connection: close`: see [`conn`].)
async fn problemify<B>(res: Response<B>) -> Response
where
    B: axum::body::HttpBody<Data = axum::body::Bytes> + Send + 'static,
    B::Error: Into<axum::BoxError>,
{
    let status = res.status();
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(error::PROBLEM_JSON.as_bytes()));
    if status.as_u16() < 400 || is_problem {
        return res.map(axum::body::Body::new);
    }
    let (parts, _) = res.into_parts();
    let mut out = ApiError::from_status(status).into_response();
    for name in [header::ALLOW, header::RETRY_AFTER] {
        if let Some(v) = parts.headers.get(&name) {
            out.headers_mut().insert(name, v.clone());
        }
    }
    out
}

/// The API router with every middleware, ready to serve (tests can drive it without a socket).
pub fn router(state: AppState) -> Router {
    use handlers::*;
    let s = state.settings;
    let routes = Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/v1/sessions", post(create_session).get(list_sessions))
        .route("/v1/sessions/{id}", get(get_session).delete(delete_session))
        .route("/v1/sessions/import", post(import_session))
        .route("/v1/sessions/{id}/export", get(export_session))
        .route("/v1/sessions/{id}/export.mcap", get(interop::export_mcap))
        .route("/v1/sessions/{id}/steps", post(post_steps))
        .route("/v1/sessions/{id}/controls", post(post_controls))
        .route("/v1/sessions/{id}/observations", post(post_observations))
        .route("/v1/sessions/{id}/pose", get(get_pose))
        .route("/v1/sessions/{id}/map", get(get_map))
        .route("/v1/sessions/{id}/covariance", get(get_covariance))
        .route("/v1/sessions/{id}/state", get(get_state))
        .route("/v1/sessions/{id}/trajectory", get(get_trajectory))
        .route("/v1/sessions/{id}/stats", get(get_stats))
        .route(
            "/v1/sessions/{id}/robots/{robot}/steps",
            post(robots::post_robot_steps),
        )
        .route(
            "/v1/sessions/{id}/robots/{robot}/pose",
            get(robots::get_robot_pose),
        )
        .route(
            "/v1/sessions/{id}/robots/{robot}/trajectory",
            get(robots::get_robot_trajectory),
        )
        .route("/v1/sessions/{id}/events", get(stream::events))
        .route("/v1/admin/drain", post(crate::cluster::drain))
        .route("/openapi.yaml", get(openapi_yaml))
        .merge(dashboard::routes())
        // Here or on the node that holds the session: after authentication (the caller's
        // scope is known), labelled by route like every other request.
        .route_layer(middleware::from_fn_with_state(
            state.clone(),
            crate::cluster::route,
        ))
        .route_layer(middleware::from_fn(metrics::label_route))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state.clone());
    let policy = policy::OriginPolicy::new(state.cors_origins.clone(), state.access.enabled());
    let cors = policy.cors();
    routes.layer(
        ServiceBuilder::new()
            // First, so no trace or log line ever holds a query token.
            .layer(middleware::from_fn(auth::lift_query_token))
            // Sees every response, however early the refusal.
            .layer(middleware::from_fn(conn::close_if_body_unread))
            .layer(TraceLayer::new_for_http())
            .layer(middleware::from_fn_with_state(
                state.metrics.clone(),
                metrics::track,
            ))
            // Before CORS, authentication and routing: a refused page learns nothing.
            .layer(middleware::from_fn_with_state(
                Arc::new(policy),
                policy::enforce,
            ))
            .option_layer(cors)
            .layer(CompressionLayer::new())
            .layer(middleware::map_response(problemify))
            // Before the body is read: a refused caller costs no upload.
            .layer(middleware::from_fn_with_state(state.clone(), auth::guard))
            .layer(middleware::from_fn_with_state(
                s.request_timeout,
                deadline::limit,
            ))
            .layer(RequestBodyLimitLayer::new(s.max_body_bytes))
            .layer(DefaultBodyLimit::max(s.max_body_bytes)),
    )
}

/// The OpenAPI document, served for tools.
async fn openapi_yaml() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/yaml"),
        )],
        openapi::yaml(),
    )
        .into_response()
}
