//! One request forwarded to the node that holds its session: method, path and query, the
//! body streamed as it arrives, the caller's credentials and the headers that change an
//! answer (`Content-Type`, `Accept`, `If-None-Match`, `Last-Event-ID`); the answer streamed
//! back as the owner sends it (an event stream stays a stream), with its status and headers
//! but the connection-level ones.

use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::http::{header, HeaderName, Method};
use axum::response::{IntoResponse, Response};
use futures_util::StreamExt;

use super::{unavailable, Cluster, FORWARDED};
use crate::http::AppState;
use crate::sessions::{Admission, SessionId};

/// Request headers the owner's answer depends on (besides the credentials).
const PASSED: [HeaderName; 4] = [
    header::CONTENT_TYPE,
    header::ACCEPT,
    header::IF_NONE_MATCH,
    HeaderName::from_static("last-event-id"),
];

/// Response headers about the connection between the two nodes, not the answer.
const HOP_BY_HOP: [HeaderName; 6] = [
    header::CONNECTION,
    header::TRANSFER_ENCODING,
    header::CONTENT_LENGTH,
    HeaderName::from_static("keep-alive"),
    header::TE,
    header::UPGRADE,
];

/// Sends `req` to `node` at `base` and relays its answer. The owner's own deadline bounds
/// the wait; an owner that stops answering (paused, or dead without closing) is noticed when
/// its lease lapses, and the caller gets a retryable 503.
pub(super) async fn send(
    cluster: &Cluster,
    app: &AppState,
    req: Request,
    id: SessionId,
    node: String,
    base: String,
) -> Response {
    let (parts, body) = req.into_parts();
    // The owner's deadline decides from here: this node's must not answer 408 ("not
    // applied") for a batch the owner may be applying. One that already passed wins.
    if let Some(a) = parts.extensions.get::<Admission>() {
        if !a.admit() {
            return crate::http::ApiError::from_status(axum::http::StatusCode::REQUEST_TIMEOUT)
                .into_response();
        }
    }
    let path = parts.uri.path_and_query().map_or("/", |p| p.as_str());
    let url = format!("{}{path}", base.trim_end_matches('/'));
    let mut out = cluster.http.request(parts.method.clone(), &url);
    for name in &PASSED {
        for v in parts.headers.get_all(name) {
            out = out.header(name, v);
        }
    }
    if let Some(auth) = crate::http::auth::credentials(&parts.headers, &parts.extensions) {
        out = out.header(header::AUTHORIZATION, auth);
    }
    out = out.header(FORWARDED, cluster.key.clone());
    if !matches!(parts.method, Method::GET | Method::HEAD) {
        out = out.body(reqwest::Body::wrap_stream(body.into_data_stream()));
    }
    let answer = tokio::select! {
        r = out.send() => r,
        () = owner_lapses(app, id, &node, cluster.ttl) => {
            cluster.forget(&id);
            return unavailable(format!(
                "node {node} ({base}), which holds session {id}, stopped answering and its lease lapsed; retry"
            ));
        }
    };
    match answer {
        Ok(r) => relay(r, app),
        Err(e) => {
            cluster.forget(&id);
            tracing::warn!(session = %id, %node, url = %base, error = %e, "a forwarded request found no answer");
            unavailable(format!(
                "node {node} ({base}), which holds session {id}, did not answer; retry"
            ))
        }
    }
}

/// The owner's answer as this node's: status, headers but the connection-level ones, the
/// body streamed (ended when this node shuts down, as its own event streams are).
fn relay(r: reqwest::Response, app: &AppState) -> Response {
    let status = r.status();
    let mut headers = r.headers().clone();
    for name in &HOP_BY_HOP {
        headers.remove(name);
    }
    let mut down = app.shutdown.subscribe();
    let stop = async move {
        let _ = down.wait_for(|s| *s).await;
    };
    let body = Body::from_stream(r.bytes_stream().take_until(Box::pin(stop)));
    let mut res = Response::new(body);
    *res.status_mut() = status;
    *res.headers_mut() = headers;
    res
}

/// Completes once `node` no longer holds a live lease on session `id` (checked every TTL):
/// it is dead or paused, and its sessions go to another node.
async fn owner_lapses(app: &AppState, id: SessionId, node: &str, ttl: Duration) {
    let Some(store) = app.registry.durable_store().cloned() else {
        return std::future::pending().await;
    };
    loop {
        tokio::time::sleep(ttl).await;
        let s = store.clone();
        let at = tokio::task::spawn_blocking(move || s.locate(&id)).await;
        if let Ok(Ok(at)) = at {
            let held = at.is_some_and(|at| at.live && at.node.as_deref() == Some(node));
            if !held {
                return;
            }
        }
    }
}
