//! `GET /v1/sessions` over the whole cluster: which of the caller's sessions exist, and which
//! node holds each, come from the store (`SessionStore::placements`); this node's own are
//! listed by the handler, and each other live node that holds some is asked for its own
//! listing (a forwarded request: the node lists its own sessions only). The result has the
//! same form and order as on one node (oldest first). A session no live node holds (its
//! owner's lease lapsed, for about one TTL until another node takes it over) and a node that
//! does not answer in time leave their sessions out.

use std::collections::{BTreeMap, HashSet};
use std::time::Duration;

use axum::extract::Request;
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::{unavailable, Cluster, FORWARDED};
use crate::http::sessions_dto::SessionList;
use crate::http::AppState;
use crate::sessions::Scope;

/// How long another node's listing may take.
const LIST_TIMEOUT: Duration = Duration::from_secs(5);

/// This node's listing (the handler's, from `next`) with the other nodes' sessions merged in.
pub(super) async fn cluster_wide(
    cluster: &Cluster,
    app: &AppState,
    scope: &Scope,
    req: Request,
    next: Next,
) -> Response {
    let auth = crate::http::auth::credentials(req.headers(), req.extensions());
    let query = req.uri().query().map(str::to_string);
    let local = next.run(req).await;
    if local.status() != StatusCode::OK {
        return local;
    }
    let Ok(bytes) = axum::body::to_bytes(local.into_body(), usize::MAX).await else {
        return unavailable("this node's listing could not be read".into());
    };
    let Ok(mut list) = serde_json::from_slice::<SessionList>(&bytes) else {
        return unavailable("this node's listing could not be read".into());
    };
    let Some(store) = app.registry.durable_store().cloned() else {
        return Json(list).into_response();
    };
    let owner = match scope {
        Scope::All => None,
        Scope::Owner(o) => Some(o.clone()),
    };
    let placed = match tokio::task::spawn_blocking(move || store.placements(owner.as_deref())).await
    {
        Ok(Ok(p)) => p,
        _ => return unavailable("the cluster's sessions could not be read from the store".into()),
    };
    let here: HashSet<String> = list
        .sessions
        .iter()
        .map(|s| s.id.clone())
        .chain(list.failed.iter().map(|f| f.id.clone()))
        .collect();
    // The other live nodes, each with the sessions the store says it holds.
    let mut elsewhere: BTreeMap<String, HashSet<String>> = BTreeMap::new();
    for (id, at) in placed {
        let id = id.to_string();
        match (at.node, at.advertise) {
            (Some(node), Some(url)) if at.live && node != cluster.node && !here.contains(&id) => {
                elsewhere.entry(url).or_default().insert(id);
            }
            _ => {}
        }
    }
    let asks = elsewhere.iter().map(|(url, ids)| {
        let path = match &query {
            Some(q) => format!("{}/v1/sessions?{q}", url.trim_end_matches('/')),
            None => format!("{}/v1/sessions", url.trim_end_matches('/')),
        };
        let mut r = cluster
            .http
            .get(path)
            .header(FORWARDED, cluster.key.clone())
            .timeout(LIST_TIMEOUT);
        if let Some(a) = &auth {
            r = r.header(header::AUTHORIZATION, a.clone());
        }
        async move {
            let theirs = match r.send().await {
                Ok(res) if res.status().is_success() => res.json::<SessionList>().await.ok(),
                _ => None,
            };
            if theirs.is_none() {
                tracing::warn!(node = %url, "no listing from a node; its sessions are left out");
            }
            (ids, theirs)
        }
    });
    for (ids, theirs) in futures_util::future::join_all(asks).await {
        let Some(theirs) = theirs else { continue };
        list.sessions
            .extend(theirs.sessions.into_iter().filter(|s| ids.contains(&s.id)));
        list.failed
            .extend(theirs.failed.into_iter().filter(|f| ids.contains(&f.id)));
        list.recovered_short.extend(
            theirs
                .recovered_short
                .into_iter()
                .filter(|s| ids.contains(&s.id)),
        );
    }
    list.sessions
        .sort_by(|a, b| a.created_at.total_cmp(&b.created_at).then(a.id.cmp(&b.id)));
    list.failed
        .sort_by(|a, b| a.created_at.total_cmp(&b.created_at).then(a.id.cmp(&b.id)));
    list.count = list.sessions.len();
    Json(list).into_response()
}
