//! `GET /v1/sessions/{id}/events`: Server-Sent Events, one `batch` event per applied batch
//! (id = session version), resumable with `Last-Event-ID` from the session's replay ring.
//!
//! Other event types: `gap` (events after the client's `Last-Event-ID` have left the ring, or
//! it lagged too far behind: re-read the map), `deleted` (the session is gone; the stream
//! ends). Streams also end when the server shuts down, so graceful shutdown never waits on them.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::Arc;

use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::stream::{self, Stream};
use tokio::sync::{broadcast, watch};

use super::dto::BatchEventDto;
use super::error::ApiError;
use super::AppState;
use crate::sessions::{BatchEvent, Session, SessionEvent};

/// Where a stream is.
struct Cursor {
    /// Keeps the hub reachable for lag recovery.
    session: Arc<Session>,
    /// Events to send before reading live ones.
    pending: VecDeque<Arc<BatchEvent>>,
    /// Send a `gap` event next.
    gap: bool,
    /// Live events.
    rx: broadcast::Receiver<SessionEvent>,
    /// Highest version sent, to drop live events already replayed.
    last: u64,
    /// Server shutdown.
    shutdown: watch::Receiver<bool>,
    /// Set after `deleted`.
    done: bool,
}

fn batch_event(ev: &BatchEvent) -> Event {
    Event::default()
        .event("batch")
        .id(ev.version.to_string())
        .json_data(BatchEventDto::from(ev))
        .unwrap_or_else(|_| Event::default().comment("unencodable event"))
}

impl Cursor {
    /// The next event, or `None` to end the stream.
    async fn next(&mut self) -> Option<Event> {
        loop {
            if self.done {
                return None;
            }
            if std::mem::take(&mut self.gap) {
                return Some(Event::default().event("gap").data(self.last.to_string()));
            }
            if let Some(ev) = self.pending.pop_front() {
                self.last = self.last.max(ev.version);
                return Some(batch_event(&ev));
            }
            let item = tokio::select! {
                _ = self.shutdown.wait_for(|s| *s) => return None,
                item = self.rx.recv() => item,
            };
            match item {
                Ok(SessionEvent::Batch(ev)) if ev.version > self.last => {
                    self.last = ev.version;
                    return Some(batch_event(&ev));
                }
                Ok(SessionEvent::Batch(_)) => {}
                Ok(SessionEvent::Deleted) => {
                    self.done = true;
                    return Some(
                        Event::default()
                            .event("deleted")
                            .data(self.session.id().to_string()),
                    );
                }
                Err(broadcast::error::RecvError::Lagged(_)) => {
                    let (missed, gap) = self.session.events().since(self.last);
                    self.pending = missed.into();
                    self.gap = gap;
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    }
}

/// One event as framed on the stream (the item layout OpenAPI 3.2 gives `text/event-stream`):
/// each event's fields, not its decoded payload.
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub struct SseFrame {
    /// `batch`, `gap` (events were missed: re-read the map) or `deleted` (the stream ends).
    event: String,
    /// Of a `batch`: the session version after it; send it back as `Last-Event-ID` to resume.
    id: Option<String>,
    /// Of a `batch`: a JSON `BatchEventDto`.
    data: String,
}

/// Streams a session's applied batches.
#[utoipa::path(get, path = "/v1/sessions/{id}/events", tag = "sessions",
    params(("id" = String, Path, description = "Session id"),
           ("Last-Event-ID" = Option<u64>, Header, description = "Resume after this version")),
    responses((status = 400, description = "invalid_query: this route takes no query parameters", body = super::dto::Problem, content_type = "application/problem+json"),
              (status = 200, description = "text/event-stream of `batch` events (data: BatchEventDto)", content_type = "text/event-stream", body = SseFrame),
              (status = 404, description = "No such session", body = super::dto::Problem, content_type = "application/problem+json")))]
pub async fn events(
    State(app): State<AppState>,
    caller: super::auth::Caller,
    Path(id): Path<String>,
    super::extract::ApiQuery(super::extract::NoQuery {}): super::extract::ApiQuery<
        super::extract::NoQuery,
    >,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let session = app.registry.get_in(&id, &caller.scope())?;
    let after = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let sub = session.events().subscribe(after);
    let cursor = Cursor {
        session,
        pending: sub.replay.into(),
        gap: sub.gap,
        rx: sub.rx,
        last: after.unwrap_or(0),
        shutdown: app.shutdown.subscribe(),
        done: false,
    };
    let s = stream::unfold(
        cursor,
        |mut c| async move { c.next().await.map(|e| (Ok(e), c)) },
    );
    Ok(Sse::new(s).keep_alive(KeepAlive::default()))
}
