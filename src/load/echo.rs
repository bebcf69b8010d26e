//! The echo baseline: the production router plus a route that parses a batch with the API's
//! own extractor and touches no filter.

use std::future::Future;

use axum::extract::Path;
use axum::routing::post;
use axum::Json;
use serde::Serialize;
use tokio::net::TcpListener;

use crate::http::dto::StepsRequest;
use crate::http::extract::ApiJson;
use crate::server::ServerConfig;

/// The production router plus the echo baseline, with the default server configuration
/// (room for at least `sessions` sessions).
pub(super) async fn serve_with_echo(
    listener: TcpListener,
    sessions: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let mut config = ServerConfig::default();
    config.limits.max_sessions = config.limits.max_sessions.max(sessions);
    let state = config.app_state();
    let app = crate::http::router(state.clone()).route("/bench/echo/{id}", post(echo));
    let policy = crate::server::ConnectionPolicy::default();
    crate::server::serve_connections(listener, None, app, policy, async move {
        shutdown.await;
        state.begin_shutdown();
    })
    .await;
    Ok(())
}

/// Reply of the echo route.
#[derive(Debug, Serialize)]
struct EchoReply {
    /// Steps parsed.
    steps: usize,
}

/// The baseline: the steps route's extractors and body type, no filter.
async fn echo(Path(_id): Path<String>, ApiJson(req): ApiJson<StepsRequest>) -> Json<EchoReply> {
    Json(EchoReply {
        steps: req.steps.len(),
    })
}
