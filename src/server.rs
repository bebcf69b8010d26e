//! The server: configuration and `serve`, which wires the registry, the router and graceful
//! shutdown onto a listener the caller bound (tests bind 127.0.0.1:0). Every listener is
//! served through [`serve_connections`] and its [`ConnectionPolicy`] (connection cap,
//! header and idle timeouts, bounded shutdown).

mod connections;
pub mod tls;

#[cfg(unix)]
pub use connections::raise_fd_limit;
pub use connections::{serve_connections, ConnectionHold, ConnectionPolicy, Drained};
pub use tls::{TlsError, TlsIdentity};

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use crate::http::auth::{Access, RateLimit, Tokens};
use crate::http::policy::CorsOrigins;
use crate::http::{router, AppState, HttpSettings};
use crate::sessions::{Limits, Registry, StoreConfig, StoreError};

/// Where sessions live.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Storage {
    /// In memory only: a restart loses every session (tests, benchmarks, demos).
    #[default]
    Memory,
    /// Durable under a data directory: the journal and a SQLite database (what `slamd serve`
    /// uses).
    Sqlite(StoreConfig),
    /// In PostgreSQL, shared by several nodes (`--store postgres://…`, see
    /// [`crate::sessions::postgres`]).
    Postgres(crate::sessions::postgres::PgConfig),
}

/// Everything `slamd serve` is configured with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerConfig {
    /// Largest request body \[bytes\].
    pub max_body_bytes: usize,
    /// Time a request may take until its response starts.
    pub request_timeout: Duration,
    /// Session and batch limits.
    pub limits: Limits,
    /// Where sessions live. The library default is memory; the CLI defaults to `./data`.
    pub storage: Storage,
    /// Accepted bearer tokens; `None`: no authentication, and loopback addresses only.
    pub tokens: Option<Arc<Tokens>>,
    /// Requests per token (anonymous callers: per address); `None`: unlimited.
    pub rate_limit: Option<RateLimit>,
    /// Connection cap, header and idle timeouts, shutdown grace.
    pub connections: ConnectionPolicy,
    /// Origins of dashboards served elsewhere that may call the API (CORS); default none.
    pub cors_origins: CorsOrigins,
    /// The certificate and key to serve TLS with; `None`: plain HTTP.
    pub tls: Option<TlsIdentity>,
    /// `--cluster-ca`: the authority other nodes' `https://` advertise URLs chain to.
    pub cluster_ca: Option<std::path::PathBuf>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        let http = HttpSettings::default();
        Self {
            max_body_bytes: http.max_body_bytes,
            request_timeout: http.request_timeout,
            limits: Limits::default(),
            storage: Storage::Memory,
            tokens: None,
            rate_limit: None,
            connections: ConnectionPolicy::default(),
            cors_origins: CorsOrigins::default(),
            tls: None,
            cluster_ca: None,
        }
    }
}

impl ServerConfig {
    fn settings(&self) -> HttpSettings {
        HttpSettings {
            max_body_bytes: self.max_body_bytes,
            request_timeout: self.request_timeout,
        }
    }

    /// The app state over a fresh in-memory registry, whatever `storage` says (router-only
    /// tests and tools); [`ServerConfig::open_state`] honours `storage`.
    pub fn app_state(&self) -> AppState {
        AppState::new(Arc::new(Registry::new(self.limits)), self.settings())
            .with_access(self.access())
            .with_cors_origins(self.cors_origins.clone())
    }

    fn access(&self) -> Access {
        Access::new(self.tokens.clone(), self.rate_limit)
    }

    /// The app state this configuration describes: with [`Storage::Sqlite`], the store is
    /// opened and every stored session recovered first. Blocking.
    pub fn open_state(&self) -> Result<AppState, StoreError> {
        match &self.storage {
            Storage::Memory => Ok(self.app_state()),
            Storage::Sqlite(store) => {
                let registry = Registry::open(self.limits, store)?;
                Ok(AppState::new(Arc::new(registry), self.settings())
                    .with_access(self.access())
                    .with_cors_origins(self.cors_origins.clone()))
            }
            Storage::Postgres(pg) => {
                let roots = match &self.cluster_ca {
                    Some(ca) => tls::read_certificates(ca)
                        .map_err(|e| StoreError::Unavailable(format!("--cluster-ca: {e}")))?,
                    None => Vec::new(),
                };
                let store = crate::sessions::postgres::PgStore::open(pg)?;
                let cluster = crate::cluster::Cluster::of(&store, roots);
                let registry = Registry::open_shared(self.limits, Arc::new(store))?;
                Ok(AppState::new(Arc::new(registry), self.settings())
                    .with_access(self.access())
                    .with_cors_origins(self.cors_origins.clone())
                    .with_cluster(cluster))
            }
        }
    }
}

/// The sockets a server answers on: the API's, and the live Foxglove endpoint's
/// (`--foxglove-addr`) if it has one. A bare listener is the API alone.
#[derive(Debug)]
pub struct Listeners {
    /// REST API v1, the dashboard, SSE.
    pub api: TcpListener,
    /// The Foxglove WebSocket endpoint ([`crate::interop::live`]).
    pub foxglove: Option<TcpListener>,
}

impl From<TcpListener> for Listeners {
    fn from(api: TcpListener) -> Self {
        Self {
            api,
            foxglove: None,
        }
    }
}

/// Serves the API on `listeners` until `shutdown` completes, then ends open event streams,
/// waits for in-flight requests to finish and checkpoints every session.
pub async fn serve(
    listener: impl Into<Listeners>,
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let policy = config.connections;
    let tls = config.tls.clone();
    let state = tokio::task::spawn_blocking(move || config.open_state())
        .await
        .map_err(std::io::Error::other)?
        .map_err(std::io::Error::other)?;
    serve_state_with(listener, state, policy, tls.as_ref(), shutdown).await
}

/// Why [`bind`] refused.
#[derive(Debug, thiserror::Error)]
pub enum BindError {
    /// No tokens and an address other computers can reach.
    #[error(
        "{addr} is not a loopback address: without a tokens file slamd serves loopback only \
         (e.g. --addr 127.0.0.1:8080). To serve the network, give one: --tokens FILE \
         (SLAMD_TOKENS; --generate-tokens creates FILE with random tokens if it is missing). \
         See \"Who may do what\" in the README"
    )]
    NotLoopback {
        /// The refused address.
        addr: SocketAddr,
    },
    /// Resolution or binding failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Binds `addr` (host:port, resolved). Without authentication every address it resolves to
/// must be loopback: an open server is never reachable from the network by accident, and
/// asking for one is an error, not a silent rebind.
pub async fn bind(addr: &str, authenticated: bool) -> Result<TcpListener, BindError> {
    let addrs: Vec<SocketAddr> = tokio::net::lookup_host(addr).await?.collect();
    if !authenticated {
        if let Some(a) = addrs.iter().find(|a| !a.ip().is_loopback()) {
            return Err(BindError::NotLoopback { addr: *a });
        }
    }
    Ok(TcpListener::bind(addrs.as_slice()).await?)
}

/// [`serve`] with a prepared state (to keep a handle on its registry) and the default
/// [`ConnectionPolicy`]. Refuses a listener on a non-loopback address when the state has no
/// tokens (see [`bind`]).
pub async fn serve_state(
    listener: impl Into<Listeners>,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    serve_state_with(listener, state, ConnectionPolicy::default(), None, shutdown).await
}

/// [`serve_state`] under `policy`, over TLS with `tls`. After the shutdown signal, event streams end, in-flight
/// requests get `policy.shutdown_grace` to finish, and every session is checkpointed; when the
/// grace passes with a request still running (a long batch), the server returns without the
/// checkpoint, which would wait for that batch: the log holds every batch, so the next start
/// replays them.
pub async fn serve_state_with(
    listeners: impl Into<Listeners>,
    state: AppState,
    policy: ConnectionPolicy,
    tls: Option<&TlsIdentity>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let Listeners {
        api: listener,
        foxglove,
    } = listeners.into();
    let addr = listener.local_addr()?;
    for l in std::iter::once(&listener).chain(foxglove.as_ref()) {
        let addr = l.local_addr()?;
        if !state.access.enabled() && !addr.ip().is_loopback() {
            return Err(std::io::Error::other(BindError::NotLoopback { addr }));
        }
    }
    let foxglove = foxglove.map(|l| {
        let (state, tls) = (state.clone(), tls.cloned());
        let mut down = state.shutdown.subscribe();
        tokio::spawn(async move {
            let stop = async move {
                let _ = down.wait_for(|s| *s).await;
            };
            let settings = crate::interop::live::LiveSettings::default();
            crate::interop::live::serve(l, state, settings, policy, tls.as_ref(), stop).await
        })
    });
    let app = router(state.clone());
    log_listening(addr, &state, tls.is_some());
    let registry = state.registry.clone();
    let maintenance = tokio::spawn(registry.clone().maintain());
    let (signalled_tx, signalled) = tokio::sync::oneshot::channel();
    let drained = serve_connections(listener, tls, app, policy, async move {
        shutdown.await;
        let _ = signalled_tx.send(tokio::time::Instant::now());
        if state.cluster.is_some() {
            // Still serving (forwarding to the new owners) while the sessions move.
            let handover = state.registry.drain();
            if tokio::time::timeout(policy.shutdown_grace, handover)
                .await
                .is_err()
            {
                tracing::warn!("the drain did not finish within the shutdown grace; the rest are checkpointed and released at shutdown");
            }
        }
        tracing::info!("shutting down");
        state.begin_shutdown();
    })
    .await;
    maintenance.abort();
    if let Some(Ok(Drained::Abandoned(open))) = match foxglove {
        Some(f) => Some(f.await),
        None => None,
    } {
        tracing::warn!(
            open,
            "Foxglove connections still open after the shutdown grace"
        );
    }
    let gave_up = |what: &str| {
        tracing::warn!(
            grace = ?policy.shutdown_grace,
            "{what} after the shutdown grace; stopping without the shutdown checkpoint (the \
             log holds every batch: the next start replays them)"
        );
    };
    if let Drained::Abandoned(open) = drained {
        gave_up(&format!("{open} connections still open"));
        return Ok(());
    }
    // No request is in flight any more: checkpoint, so the next start replays nothing. A
    // batch whose client left may still hold its session; the grace bounds that wait too.
    let signalled = signalled
        .await
        .unwrap_or_else(|_| tokio::time::Instant::now());
    let deadline = signalled + policy.shutdown_grace;
    let checkpoint = tokio::task::spawn_blocking(move || registry.shutdown());
    match tokio::time::timeout_at(deadline, checkpoint).await {
        Ok(done) => done.map_err(std::io::Error::other)?,
        Err(_) => gave_up("a batch still running"),
    }
    Ok(())
}

/// Says where the server listens and how it is protected, warning when tokens would cross the
/// network in clear.
fn log_listening(addr: SocketAddr, state: &AppState, tls: bool) {
    let scheme = if tls { "https" } else { "http" };
    match &state.access.tokens {
        Some(t) => {
            tracing::info!(%addr, scheme, tokens = t.len(), "slamd listening; bearer tokens required");
            if !tls && !addr.ip().is_loopback() {
                tracing::warn!(
                    %addr,
                    "bearer tokens will cross the network in clear: serve TLS (--tls-cert, \
                     --tls-key) or put a TLS reverse proxy in front (README: \"TLS\")"
                );
            }
        }
        None => tracing::info!(
            %addr,
            scheme,
            "slamd listening without authentication (no --tokens): loopback only"
        ),
    }
}

/// Where a client on this machine reaches a server listening on `addr`: a wildcard address
/// (`0.0.0.0`, `::`) is reached on its family's loopback.
pub fn loopback_for(addr: SocketAddr) -> SocketAddr {
    use std::net::{Ipv4Addr, Ipv6Addr};
    let mut addr = addr;
    if addr.ip().is_unspecified() {
        addr.set_ip(match addr {
            SocketAddr::V4(_) => Ipv4Addr::LOCALHOST.into(),
            SocketAddr::V6(_) => Ipv6Addr::LOCALHOST.into(),
        });
    }
    addr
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
