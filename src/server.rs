//! The server: configuration and `serve`, which wires the registry, the router and graceful
//! shutdown onto a listener the caller bound (tests bind 127.0.0.1:0).

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use crate::http::{router, AppState, HttpSettings};
use crate::sessions::{Limits, Registry};

/// Everything `slamd serve` is configured with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerConfig {
    /// Largest request body [bytes].
    pub max_body_bytes: usize,
    /// Time a request may take until its response starts.
    pub request_timeout: Duration,
    /// Session and batch limits.
    pub limits: Limits,
    /// Where durable state will live (accepted, not used yet).
    pub data_dir: PathBuf,
}

impl Default for ServerConfig {
    fn default() -> Self {
        let http = HttpSettings::default();
        Self {
            max_body_bytes: http.max_body_bytes,
            request_timeout: http.request_timeout,
            limits: Limits::default(),
            data_dir: PathBuf::from("./data"),
        }
    }
}

impl ServerConfig {
    /// The app state this configuration describes.
    pub fn app_state(&self) -> AppState {
        let settings = HttpSettings {
            max_body_bytes: self.max_body_bytes,
            request_timeout: self.request_timeout,
        };
        AppState::new(Arc::new(Registry::new(self.limits)), settings)
    }
}

/// Serves the API on `listener` until `shutdown` completes, then ends open event streams and
/// waits for in-flight requests to finish.
pub async fn serve(
    listener: TcpListener,
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let state = config.app_state();
    serve_state(listener, state, shutdown).await
}

/// [`serve`] with a prepared state (to keep a handle on its registry).
pub async fn serve_state(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(state.clone());
    if let Ok(addr) = listener.local_addr() {
        tracing::info!(%addr, "slamd listening");
    }
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown.await;
            tracing::info!("shutting down");
            state.begin_shutdown();
        })
        .await
}

/// Completes on SIGINT (Ctrl-C) or, on Unix, SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
