//! Several nodes over one shared store (`--store postgres://…`, issue #20): any node answers
//! any request. The one place that decides whether a request is answered here or by another
//! node is [`route`], a middleware on the API's routes (the handlers do not know of it):
//!
//! - a request for a session this node holds is answered here;
//! - a request for a session another *live* node holds (its lease unexpired, its
//!   `--advertise` URL known) is forwarded there (`forward`), streamed both ways;
//! - anything else (no such session, a session outside the caller's scope, one whose owner's
//!   lease lapsed) goes to the handler, which answers 404 or a retryable 503 and wakes the
//!   takeover, as on one node;
//! - `GET /v1/sessions` lists the caller's sessions of the whole cluster (`list`).
//!
//! # Why forwarding keeps the edge rules and the tokens
//!
//! The receiving node runs its whole edge first — `Host`, `Origin`, CORS, the token, its role
//! and rate — exactly as for a session of its own. The forwarded request then carries the
//! caller's `Authorization` (a `?access_token=` as the header), never a credential of the
//! node's, so the owner authenticates and scopes it again, as if the caller had come to it
//! directly; the `Host` sent is the owner's own (from its `--advertise` URL), which passes
//! its `Host` rule as any direct request to it does, and no `Origin` is sent (the receiver
//! enforced it; a request without `Origin` is what every non-browser client sends). So a
//! forwarded request can do nothing its caller could not do by calling the owner itself.
//!
//! Forwarded requests are marked with the cluster's forwarding key (a secret made by the
//! first node and kept in the database, `slamd_cluster`; see `Cluster::take_marker`). The
//! mark grants nothing: it only tells the owner not to forward the request again (loop
//! protection: a session that moved meanwhile is answered with a retryable 503) and to list
//! only its own sessions. A mark without the right key is removed and ignored.

mod forward;
mod list;

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderName, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::http::auth::Caller;
use crate::http::{ApiError, AppState};
use crate::sessions::storage::SessionStore;
use crate::sessions::{Scope, SessionId};

/// The header a forwarded request carries the cluster's forwarding key in.
pub const FORWARDED: HeaderName = HeaderName::from_static("x-slamd-forwarded");

/// What a node needs to forward requests to the others.
#[derive(Debug)]
pub struct Cluster {
    /// Node-to-node requests (no overall timeout: event streams last).
    http: reqwest::Client,
    /// The cluster's forwarding key.
    key: HeaderValue,
    /// This node's id.
    node: String,
    /// The lease TTL: how often a forwarded request checks that its owner still lives.
    ttl: Duration,
    /// Where other nodes' sessions were lately ([`Cluster::place_of`]).
    places: std::sync::Mutex<HashMap<SessionId, Place>>,
}

impl Cluster {
    /// The cluster of a shared store; `None` for a store of one node. `roots`
    /// (`--cluster-ca`): the authorities other nodes' `https://` advertise URLs chain to.
    pub fn of(
        store: &dyn SessionStore,
        roots: Vec<rustls::pki_types::CertificateDer<'static>>,
    ) -> Option<Self> {
        if !store.shared() {
            return None;
        }
        let mut key = HeaderValue::from_str(&store.forwarding_key()?).ok()?;
        key.set_sensitive(true);
        let ttl = store.lease_ttl().unwrap_or(Duration::from_secs(5));
        let mut trusted = rustls::RootCertStore::empty();
        for c in roots {
            if let Err(e) = trusted.add(c) {
                tracing::warn!(error = %e, "a --cluster-ca certificate is not usable; skipped");
            }
        }
        let tls = rustls::ClientConfig::builder_with_provider(crate::server::tls::provider())
            .with_safe_default_protocol_versions()
            .ok()?
            .with_root_certificates(trusted)
            .with_no_client_auth();
        let http = reqwest::Client::builder()
            .use_preconfigured_tls(tls)
            .connect_timeout(ttl.max(Duration::from_secs(1)))
            .pool_idle_timeout(Duration::from_secs(30))
            .build()
            .ok()?;
        Some(Self {
            http,
            key,
            node: store.node()?.to_string(),
            ttl,
            places: std::sync::Mutex::default(),
        })
    }

    /// Removes the forwarding mark from `req`; true when it carried the cluster's key (a
    /// request another node forwarded). Compared in constant time.
    fn take_marker(&self, req: &mut Request) -> bool {
        let marked = {
            let mut all = req.headers().get_all(FORWARDED).iter();
            match (all.next(), all.next()) {
                (Some(v), None) => same(v.as_bytes(), self.key.as_bytes()),
                _ => false,
            }
        };
        req.headers_mut().remove(FORWARDED);
        marked
    }
}

/// Whether `a == b`, in time independent of where they differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// The session a route template names (`/v1/sessions/{id}…`), when the id parses.
fn session_of(template: &str, path: &str) -> Option<SessionId> {
    if !template.starts_with("/v1/sessions/{id}") {
        return None;
    }
    path.split('/').nth(3)?.parse().ok()
}

/// Middleware on the API's routes: answered here, or by the node that holds the session
/// (see the module docs).
pub async fn route(
    State(app): State<AppState>,
    template: Option<MatchedPath>,
    mut req: Request,
    next: Next,
) -> Response {
    let Some(cluster) = app.cluster.clone() else {
        return next.run(req).await;
    };
    if cluster.take_marker(&mut req) {
        return next.run(req).await;
    }
    let Some(template) = template else {
        return next.run(req).await;
    };
    let caller = req.extensions().get::<Caller>().cloned();
    let scope = caller.as_ref().map_or(Scope::All, Caller::scope);
    if template.as_str() == "/v1/sessions" && req.method() == Method::GET {
        return list::cluster_wide(&cluster, &app, &scope, req, next).await;
    }
    let Some(id) = session_of(template.as_str(), req.uri().path()) else {
        return next.run(req).await;
    };
    if app.registry.holds(&id) {
        return next.run(req).await;
    }
    match cluster.place_of(&app, id).await {
        Some(p) if scope.sees(p.owner.as_deref()) => {
            forward::send(&cluster, &app, req, id, p.node, p.url).await
        }
        _ => next.run(req).await,
    }
}

/// Where a session another live node holds is, as [`Cluster::place_of`] found it.
#[derive(Debug, Clone)]
struct Place {
    /// The session's owner (the token's), for the caller's scope.
    owner: Option<String>,
    /// The node that holds it.
    node: String,
    /// Its `--advertise` URL.
    url: String,
    /// Until when this is taken as true without asking the store again.
    until: Instant,
}

/// Places remembered at most this many; older ones are dropped first.
const PLACES: usize = 4096;

impl Cluster {
    /// The live node other than this one that holds session `id`, from the store, or as
    /// remembered for a third of the lease TTL (at most 1 s): a place that went stale
    /// meanwhile sends the request to a node that no longer holds the session, which answers
    /// a retryable 503 without forwarding it again, or to a node that is gone ([`forward`]
    /// forgets the place then).
    async fn place_of(&self, app: &AppState, id: SessionId) -> Option<Place> {
        let now = Instant::now();
        if let Some(p) = self.places().get(&id).filter(|p| p.until > now) {
            return Some(p.clone());
        }
        let store = app.registry.durable_store().cloned()?;
        let at = tokio::task::spawn_blocking(move || store.locate(&id))
            .await
            .ok()?
            .ok()??;
        let place = match (at.node, at.advertise) {
            (Some(node), Some(url)) if at.live && node != self.node => Place {
                owner: at.owner,
                node,
                url,
                until: now + (self.ttl / 3).min(Duration::from_secs(1)),
            },
            _ => {
                self.forget(&id);
                return None;
            }
        };
        let mut places = self.places();
        if places.len() >= PLACES {
            places.retain(|_, p| p.until > now);
            if places.len() >= PLACES {
                places.clear();
            }
        }
        places.insert(id, place.clone());
        Some(place)
    }

    /// Forgets where session `id` was (its node did not answer).
    fn forget(&self, id: &SessionId) {
        self.places().remove(id);
    }

    fn places(&self) -> std::sync::MutexGuard<'_, HashMap<SessionId, Place>> {
        self.places
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// A retryable 503 (the caller sends the request again, to this node or another).
fn unavailable(detail: String) -> Response {
    let mut res = ApiError::new(
        StatusCode::SERVICE_UNAVAILABLE,
        "storage_unavailable",
        detail,
    )
    .into_response();
    res.headers_mut().insert(
        axum::http::header::RETRY_AFTER,
        HeaderValue::from_static("1"),
    );
    res
}

/// What `POST /v1/admin/drain` answers.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct DrainDto {
    /// Whether the node is draining (false: a node of one, with nothing to hand over to).
    pub draining: bool,
    /// Sessions it held when the drain began; `/healthz` shows how many it still owns.
    pub sessions: usize,
}

/// Drains this node: no new sessions, no takeovers, its sessions handed to the other nodes
/// (see `sessions/registry/drain.rs`). Answered at once; the handover goes on in the
/// background (`/healthz`: `store.draining`, `store.owned`).
#[utoipa::path(post, path = "/v1/admin/drain", tag = "ops",
    responses((status = 202, body = DrainDto),
              (status = 403, description = "forbidden: an admin token is needed", body = crate::http::dto::Problem, content_type = "application/problem+json")))]
pub async fn drain(State(app): State<AppState>) -> Response {
    let sessions = app.registry.len();
    let shared = app.registry.begin_drain();
    if shared {
        let registry: Arc<_> = app.registry.clone();
        tokio::spawn(async move { registry.drain().await });
    }
    (
        StatusCode::ACCEPTED,
        Json(DrainDto {
            draining: shared,
            sessions,
        }),
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_session_routes_name_a_session() {
        let id = uuid::Uuid::new_v4();
        let path = format!("/v1/sessions/{id}/steps");
        assert_eq!(session_of("/v1/sessions/{id}/steps", &path), Some(id));
        assert_eq!(
            session_of(
                "/v1/sessions/{id}/robots/{robot}/pose",
                &format!("/v1/sessions/{id}/robots/r1/pose")
            ),
            Some(id)
        );
        assert_eq!(
            session_of("/v1/sessions/import", "/v1/sessions/import"),
            None
        );
        assert_eq!(session_of("/v1/sessions/{id}", "/v1/sessions/nope"), None);
        assert_eq!(session_of("/healthz", "/healthz"), None);
    }

    #[test]
    fn keys_compare_whole() {
        assert!(same(b"abc", b"abc"));
        assert!(!same(b"abc", b"abd"));
        assert!(!same(b"abc", b"ab"));
        assert!(!same(b"", b"a"));
    }
}
