//! The request timeout (`--request-timeout`): the time a request may take until its response
//! starts, except that a batch admitted to its session in time is answered when it is done.
//!
//! A plain timeout around the whole request answered `408` while the batch it had cut short
//! went on being applied (the apply must survive a dropped request, or memory would fall
//! behind the log), and a client retrying without `seq` applied it twice. Here the deadline
//! and the batch race on the request's [`Admission`] (in its extensions, handed to
//! [`crate::sessions::Session::submit_within`]): `408 request_timeout` now always means
//! "not applied" — the body was still arriving, or the batch was still waiting for its turn
//! behind earlier batches of its session — and a batch that got its turn first is answered
//! with its result however long it takes. Routes that apply nothing time out as before.

use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use crate::sessions::Admission;

/// Middleware: answers `408 request_timeout` when `timeout` passes before the response
/// starts, unless the request's batch was admitted first (then its answer is awaited).
pub async fn limit(State(timeout): State<Duration>, mut req: Request, next: Next) -> Response {
    let admission = Admission::new();
    req.extensions_mut().insert(admission.clone());
    let mut response = std::pin::pin!(next.run(req));
    tokio::select! {
        biased;
        res = &mut response => res,
        () = tokio::time::sleep(timeout) => {
            if admission.expire() {
                ApiError::from_status(StatusCode::REQUEST_TIMEOUT).into_response()
            } else {
                response.await
            }
        }
    }
}
