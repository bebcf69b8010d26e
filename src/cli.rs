//! The command line's serving options, shared by `slamd serve` and `slamd demo`, and the
//! configuration file they may be read from.
//!
//! # The configuration file (`--config slamd.toml`)
//!
//! Its keys are the long flag names with `_` for `-`, at top level, and every serving flag has
//! one (flags added later too: the keys are read off the command-line definition, not listed
//! here). A flag given on the command line beats its environment variable, which beats the
//! file; an unknown key is an error, not silently ignored.
//!
//! ```toml
//! addr = "0.0.0.0:8080"
//! data_dir = "/var/lib/slamd"
//! tokens = "/etc/slamd/tokens.json"
//! durability = "fsync"
//! rate_limit = 50
//! ```
//!
//! Relative paths are relative to the working directory, as on the command line.

use std::ffi::OsString;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::http::auth::{generate_tokens_file, RateLimit, Tokens};
use crate::http::policy::CorsOrigins;
use crate::server::tls::{pinned_client_config, read_certificates};
use crate::server::{ConnectionPolicy, ServerConfig, Storage, TlsIdentity};
use crate::sessions::{Durability, Limits, StoreConfig};

/// The serving options of `slamd serve` and `slamd demo`. Each is a flag, an environment
/// variable and a key of the `--config` file (see [`with_config_file`]).
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "SLAMD_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Also serve a Foxglove WebSocket endpoint (`foxglove.websocket.v1`) on this address,
    /// e.g. 127.0.0.1:8765: every session the caller's token may see, live. Same tokens,
    /// `Origin` rules and TLS as the API (see docs/interop.md).
    #[arg(long, env = "SLAMD_FOXGLOVE_ADDR", value_name = "ADDR")]
    pub foxglove_addr: Option<String>,
    /// Directory of the durable session store (`journal/`, the input log; `slamd.db`, SQLite);
    /// created if missing. Default: `./data` for `serve`; `demo` keeps its sessions in memory
    /// unless given one.
    #[arg(long, env = "SLAMD_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Keep sessions in PostgreSQL instead of --data-dir (which is then ignored), shared by
    /// every node given the same URL: `postgres://user:password@host:5432/db`, with
    /// `?sslmode=require` or `verify-full` (with --store-ca) for TLS. See docs/scale-out.md.
    #[arg(long, env = "SLAMD_STORE", value_name = "URL")]
    pub store: Option<String>,
    /// PEM certificate of the authority the database's certificate chains to (a private CA
    /// or a managed service's bundle), for `sslmode=require|verify-full`.
    #[arg(long, env = "SLAMD_STORE_CA", value_name = "FILE", requires = "store")]
    pub store_ca: Option<PathBuf>,
    /// This node's name in the cluster (`--store`): stable across restarts, unique per node.
    /// Default: the host name.
    #[arg(long, env = "SLAMD_NODE_ID", value_name = "NAME", requires = "store")]
    pub node_id: Option<String>,
    /// The URL other nodes and clients reach this node at (`--store`), e.g.
    /// `http://10.0.0.5:8080`. Default: `http://` and --addr.
    #[arg(long, env = "SLAMD_ADVERTISE", value_name = "URL", requires = "store")]
    pub advertise: Option<String>,
    /// PEM certificate(s) of the authority other nodes' `https://` `--advertise` URLs chain
    /// to (`--store`): requests forwarded to them check it. Without it, forwarding speaks
    /// `http://` only.
    #[arg(
        long,
        env = "SLAMD_CLUSTER_CA",
        value_name = "FILE",
        requires = "store"
    )]
    pub cluster_ca: Option<PathBuf>,
    /// Seconds a node's lease on its sessions lasts without renewal (`--store`): after a crash
    /// its sessions move to other nodes within about this long.
    #[arg(long, env = "SLAMD_LEASE_TTL", default_value_t = 5.0)]
    pub lease_ttl: f64,
    /// Keep sessions in memory only (a restart loses them); ignores --data-dir.
    #[arg(long, env = "SLAMD_NO_PERSIST")]
    pub no_persist: bool,
    /// `fsync`: every acknowledged batch survives power loss. `os`: it survives a crash of
    /// the process (the OS writes it out later); faster.
    #[arg(long, env = "SLAMD_DURABILITY", default_value = "fsync")]
    pub durability: Durability,
    /// Checkpoint each session every N batches, so a restart replays at most about N.
    #[arg(long, env = "SLAMD_SNAPSHOT_EVERY", default_value_t = crate::sessions::store::DEFAULT_SNAPSHOT_EVERY,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    /// Log records (batches of all sessions) past a quiet session's oldest needed batch before
    /// it is made to checkpoint: bounds the log when sessions stop posting.
    #[arg(long, env = "SLAMD_LOG_SPAN", default_value_t = crate::sessions::store::DEFAULT_LOG_SPAN,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub log_span: u64,
    /// Largest request body in bytes.
    #[arg(long, env = "SLAMD_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Most steps in one batch.
    #[arg(long, env = "SLAMD_MAX_STEPS_PER_BATCH", default_value_t = 5000)]
    pub max_steps_per_batch: usize,
    /// Most sightings in one step.
    #[arg(long, env = "SLAMD_MAX_SIGHTINGS_PER_STEP", default_value_t = 2000)]
    pub max_sightings_per_step: usize,
    /// Most live sessions.
    #[arg(long, env = "SLAMD_MAX_SESSIONS", default_value_t = 1024)]
    pub max_sessions: usize,
    /// Largest `max_landmarks` a session may ask for.
    #[arg(long, env = "SLAMD_MAX_LANDMARKS", default_value_t = 10_000)]
    pub max_landmarks: usize,
    /// How far a step's seq may be above the last applied one (and the first seq above 0).
    #[arg(long, env = "SLAMD_MAX_SEQ_GAP", default_value_t = crate::sessions::seqs::DEFAULT_MAX_SEQ_GAP,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_seq_gap: u64,
    /// Server-wide memory budget \[bytes\] for session state (covariance, mean, trajectory) and
    /// large reads in flight; default half of the physical memory or of the cgroup's limit.
    #[arg(long, env = "SLAMD_MAX_MEMORY")]
    pub max_memory: Option<u64>,
    /// Poses kept per session trajectory.
    #[arg(long, env = "SLAMD_TRAJECTORY_CAPACITY", default_value_t = 100_000)]
    pub trajectory_capacity: usize,
    /// Seconds a request may take until its response starts (408); a batch that got its
    /// turn in its session's queue within them is answered when it is done.
    #[arg(long, env = "SLAMD_REQUEST_TIMEOUT", default_value_t = 30.0)]
    pub request_timeout: f64,
    /// Seconds a request's headers may take to arrive (from the connection's accept, or from
    /// its first byte after an idle pause) before the connection is closed.
    #[arg(long, env = "SLAMD_HEADER_TIMEOUT", default_value_t = 10.0)]
    pub header_timeout: f64,
    /// Seconds a connection may stay open with no request in flight (keep-alive), or with a
    /// response the client does not read, before it is closed. Event streams send a comment
    /// every 15 s: keep it above that.
    #[arg(long, env = "SLAMD_IDLE_TIMEOUT", default_value_t = 60.0)]
    pub idle_timeout: f64,
    /// Most connections open at once; further clients wait in the listen backlog. Lowered
    /// to fit the open-files limit (raised to its hard limit at start).
    #[arg(long, env = "SLAMD_MAX_CONNECTIONS", default_value_t = 4096,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub max_connections: u64,
    /// Seconds in-flight requests get to finish after SIGTERM/Ctrl-C before slamd exits
    /// without them (their batches are in the log and replay at the next start).
    #[arg(long, env = "SLAMD_SHUTDOWN_GRACE", default_value_t = 20.0)]
    pub shutdown_grace: f64,
    /// Tokens file (JSON; see the README): require a bearer token on every data route. Without
    /// one nothing is checked and only loopback addresses are served.
    #[arg(long, env = "SLAMD_TOKENS")]
    pub tokens: Option<PathBuf>,
    /// When the `--tokens` file does not exist, create it (mode 0600) with a random admin, write
    /// and read token, and log where it is: a first start that is safe on the network (the
    /// container image does this).
    #[arg(long, env = "SLAMD_GENERATE_TOKENS", requires = "tokens")]
    pub generate_tokens: bool,
    /// PEM certificate chain (leaf first) to serve HTTPS with; needs --tls-key. Tokens then
    /// never cross the network in clear.
    #[arg(
        long,
        env = "SLAMD_TLS_CERT",
        value_name = "FILE",
        requires = "tls_key"
    )]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert (PKCS#8, PKCS#1 or SEC1).
    #[arg(
        long,
        env = "SLAMD_TLS_KEY",
        value_name = "FILE",
        requires = "tls_cert"
    )]
    pub tls_key: Option<PathBuf>,
    /// A TOML file of these options: its keys are the long flag names with `_` for `-`, at top
    /// level (`addr = "0.0.0.0:8080"`, `data_dir = "/var/lib/slamd"`, `no_persist = true`, …).
    /// A flag beats its environment variable, which beats the file.
    #[arg(long, env = "SLAMD_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Most live sessions of one owner.
    #[arg(long, env = "SLAMD_MAX_SESSIONS_PER_OWNER", default_value_t = 256)]
    pub max_sessions_per_owner: usize,
    /// Requests per second per token (anonymous callers: per address); 0 turns it off.
    #[arg(long, env = "SLAMD_RATE_LIMIT", default_value_t = 0)]
    pub rate_limit: u32,
    /// Requests a token may send at once above its rate (default: one second's worth).
    #[arg(long, env = "SLAMD_RATE_BURST")]
    pub rate_burst: Option<u32>,
    /// Origin (`https://host[:port]`) of a dashboard served elsewhere that may call the API
    /// from its pages (CORS); repeat for more. Default: none, same-origin pages only.
    #[arg(
        long = "cors-origin",
        env = "SLAMD_CORS_ORIGINS",
        value_delimiter = ','
    )]
    pub cors_origins: Vec<String>,
}

impl ServeArgs {
    /// The server configuration these options describe. `default_data_dir`: where sessions
    /// live without `--data-dir` (`None`: in memory).
    pub fn server_config(&self, default_data_dir: Option<&Path>) -> Result<ServerConfig, String> {
        let secs = |flag: &str, v: f64| {
            Duration::try_from_secs_f64(v).map_err(|e| format!("--{flag}: {e}"))
        };
        let request_timeout = secs("request-timeout", self.request_timeout)?;
        let connections = ConnectionPolicy {
            header_timeout: secs("header-timeout", self.header_timeout)?,
            idle_timeout: secs("idle-timeout", self.idle_timeout)?,
            max_connections: usize::try_from(self.max_connections).unwrap_or(usize::MAX),
            shutdown_grace: secs("shutdown-grace", self.shutdown_grace)?,
        };
        let tokens = match &self.tokens {
            None => None,
            Some(p) => {
                if self.generate_tokens && !p.exists() {
                    let admin = generate_tokens_file(p)
                        .map_err(|e| format!("--generate-tokens {}: {e}", p.display()))?;
                    tracing::warn!(file = %p.display(), admin_token = %admin,
                        "created a tokens file with a random admin, write and read token; \
                         read the others from the file");
                }
                Some(Arc::new(Tokens::load(p).map_err(|e| e.to_string())?))
            }
        };
        let rate_limit = match NonZeroU32::new(self.rate_limit) {
            None => None,
            Some(per_second) => Some(RateLimit {
                per_second,
                burst: match self.rate_burst {
                    None => per_second,
                    Some(b) => NonZeroU32::new(b).ok_or("--rate-burst must be at least 1")?,
                },
            }),
        };
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                Some(TlsIdentity::load(cert, key).map_err(|e| e.to_string())?)
            }
            _ => None,
        };
        if let Some(ca) = &self.cluster_ca {
            crate::server::tls::read_certificates(ca).map_err(|e| format!("--cluster-ca: {e}"))?;
        }
        Ok(ServerConfig {
            tls,
            cluster_ca: self.cluster_ca.clone(),
            connections,
            cors_origins: CorsOrigins::parse(&self.cors_origins)?,
            tokens,
            rate_limit,
            max_body_bytes: self.max_body_bytes,
            request_timeout,
            storage: match (
                self.no_persist,
                self.data_dir.as_deref().or(default_data_dir),
            ) {
                (false, _) if self.store.is_some() => self.postgres()?,
                (true, _) | (false, None) => Storage::Memory,
                (false, Some(dir)) => Storage::Sqlite(StoreConfig {
                    dir: dir.to_path_buf(),
                    durability: self.durability,
                    snapshot_every: self.snapshot_every,
                    log_span: self.log_span,
                }),
            },
            limits: Limits {
                max_sessions: self.max_sessions,
                max_sessions_per_owner: self.max_sessions_per_owner,
                max_steps_per_batch: self.max_steps_per_batch,
                max_sightings_per_step: self.max_sightings_per_step,
                max_landmarks_cap: self.max_landmarks,
                max_seq_gap: self.max_seq_gap,
                max_memory: self
                    .max_memory
                    .or_else(crate::sessions::memory::default_limit)
                    .unwrap_or(u64::MAX),
                trajectory_capacity: self.trajectory_capacity,
                ..Limits::default()
            },
        })
    }
}

impl ServeArgs {
    /// `--store postgres://…` and the cluster flags.
    fn postgres(&self) -> Result<Storage, String> {
        let url = self.store.clone().unwrap_or_default();
        if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err("--store: a postgres:// (or postgresql://) URL".into());
        }
        crate::sessions::postgres::Target::parse(&url, self.store_ca.as_deref())
            .map_err(|e| e.to_string())?;
        if self.data_dir.is_some() {
            tracing::warn!("--data-dir is ignored: sessions are kept in the --store database");
        }
        let lease_ttl = Duration::try_from_secs_f64(self.lease_ttl)
            .ok()
            .filter(|d| *d >= Duration::from_millis(300))
            .ok_or("--lease-ttl: at least 0.3 seconds")?;
        let node_id = match &self.node_id {
            Some(n) => n.clone(),
            None => std::fs::read_to_string("/etc/hostname")
                .ok()
                .map(|h| h.trim().to_string())
                .filter(|h| !h.is_empty())
                .unwrap_or_else(|| "slamd".into()),
        };
        Ok(Storage::Postgres(crate::sessions::postgres::PgConfig {
            url,
            ca: self.store_ca.clone(),
            node_id,
            advertise: Some(
                self.advertise
                    .clone()
                    .unwrap_or_else(|| format!("http://{}", self.addr)),
            ),
            lease_ttl,
            snapshot_every: self.snapshot_every,
            checkpoint_chunk: crate::sessions::postgres::CHECKPOINT_CHUNK,
        }))
    }
}

/// File descriptors kept free of connections: the journal, SQLite, the listener, logs.
const RESERVED_FDS: u64 = 64;

/// Raises the open-files soft limit to the hard one and lowers the connection cap to what
/// the limit can hold, so the cap, not `EMFILE`, is what a flood of connections meets.
pub fn fit_fd_limit(policy: &mut ConnectionPolicy) {
    #[cfg(unix)]
    match crate::server::raise_fd_limit() {
        Ok(limit) => {
            let fit =
                usize::try_from(limit.saturating_sub(RESERVED_FDS).max(1)).unwrap_or(usize::MAX);
            if policy.max_connections > fit {
                tracing::warn!(
                    limit,
                    max_connections = fit,
                    "the open-files limit is below --max-connections; lowering the cap"
                );
                policy.max_connections = fit;
            }
        }
        Err(e) => tracing::warn!(error = %e, "could not raise the open-files limit"),
    }
    #[cfg(not(unix))]
    let _ = (policy, RESERVED_FDS);
}

/// Why a configuration file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    /// The file cannot be read.
    #[error("--config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not TOML, or a key or value does not fit.
    #[error("--config {path}: {detail}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

/// The command line `args` (program name first) with the options of the `--config` file (or
/// `SLAMD_CONFIG`) of a `serve` or `demo` command added as flags, each unless the command line
/// gives that flag or its environment variable is set. `cli` is the whole command-line
/// definition; the keys are checked against the subcommand's long flags.
pub fn with_config_file(
    args: Vec<OsString>,
    cli: &clap::Command,
) -> Result<Vec<OsString>, ConfigFileError> {
    let Some(sub) = args
        .iter()
        .skip(1)
        .find(|a| !a.to_string_lossy().starts_with('-'))
    else {
        return Ok(args);
    };
    let Some(command) = cli.find_subcommand(sub) else {
        return Ok(args);
    };
    if command
        .get_arguments()
        .all(|a| a.get_long() != Some("config"))
    {
        return Ok(args);
    }
    let given = |long: &str| {
        let flag = format!("--{long}");
        let prefix = format!("--{long}=");
        args.iter().any(|a| {
            let a = a.to_string_lossy();
            a == flag || a.starts_with(&prefix)
        })
    };
    let path = match flag_value(&args, "config") {
        Some(p) => PathBuf::from(p),
        None => match std::env::var_os("SLAMD_CONFIG") {
            Some(p) if !given("config") => PathBuf::from(p),
            _ => return Ok(args),
        },
    };
    let text = std::fs::read_to_string(&path).map_err(|source| ConfigFileError::Read {
        path: path.clone(),
        source,
    })?;
    let invalid = |detail: String| ConfigFileError::Invalid {
        path: path.clone(),
        detail,
    };
    let table: toml::Table = toml::from_str(&text).map_err(|e| invalid(e.to_string()))?;
    let mut out = args.clone();
    for (key, value) in &table {
        let long = key.replace('_', "-");
        let arg = command
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()) && long != "config")
            .ok_or_else(|| {
                invalid(format!(
                    "unknown key `{key}` (keys are `slamd {sub} --help`'s long flags, with _ for -)",
                    sub = sub.to_string_lossy()
                ))
            })?;
        if given(&long) || arg.get_env().is_some_and(|e| std::env::var_os(e).is_some()) {
            continue;
        }
        let takes_value = arg.get_action().takes_values();
        match value {
            toml::Value::Boolean(b) if !takes_value => {
                if *b {
                    out.push(format!("--{long}").into());
                }
            }
            toml::Value::Array(items) if takes_value => {
                for item in items {
                    out.push(format!("--{long}").into());
                    out.push(scalar(key, item).map_err(invalid)?.into());
                }
            }
            v if takes_value => {
                out.push(format!("--{long}").into());
                out.push(scalar(key, v).map_err(invalid)?.into());
            }
            v => {
                return Err(invalid(format!(
                    "`{key}` is a switch: true or false (got {})",
                    v.type_str()
                )))
            }
        }
    }
    Ok(out)
}

/// The value of `--name VALUE` or `--name=VALUE` in `args`.
fn flag_value(args: &[OsString], name: &str) -> Option<OsString> {
    let flag = format!("--{name}");
    let prefix = format!("--{name}=");
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if s == flag {
            return it.next().cloned();
        }
        if let Some(v) = s.strip_prefix(&prefix) {
            return Some(v.into());
        }
    }
    None
}

/// A TOML scalar as the text a flag takes.
fn scalar(key: &str, v: &toml::Value) -> Result<String, String> {
    match v {
        toml::Value::String(s) => Ok(s.clone()),
        toml::Value::Integer(i) => Ok(i.to_string()),
        toml::Value::Float(f) => Ok(f.to_string()),
        toml::Value::Boolean(b) => Ok(b.to_string()),
        other => Err(format!(
            "`{key}`: a string, number or boolean (got {})",
            other.type_str()
        )),
    }
}

/// The command line of `slamd healthcheck`.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthcheckArgs {
    /// The server's address, as given to `serve --addr` (a wildcard address such as
    /// `0.0.0.0:8080` is checked on loopback).
    #[arg(long, env = "SLAMD_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
    /// The certificate the server serves (`serve --tls-cert`): check over HTTPS, trusting
    /// exactly that certificate whatever address it is reached at.
    #[arg(long, env = "SLAMD_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
}

/// `GET /healthz` on the server at `args.addr`: `Ok` on a 200 whose status is `ok`.
pub async fn healthcheck(args: &HealthcheckArgs) -> Result<(), String> {
    let timeout =
        Duration::try_from_secs_f64(args.timeout).map_err(|e| format!("--timeout: {e}"))?;
    let addr: std::net::SocketAddr = match args.addr.parse() {
        Ok(a) => a,
        Err(_) => tokio::net::lookup_host(&args.addr)
            .await
            .map_err(|e| format!("{}: {e}", args.addr))?
            .next()
            .ok_or_else(|| format!("{}: no address", args.addr))?,
    };
    let addr = crate::server::loopback_for(addr);
    let mut http = reqwest::Client::builder().timeout(timeout);
    let scheme = match &args.tls_cert {
        None => "http",
        Some(cert) => {
            let leaf = read_certificates(cert)
                .map_err(|e| e.to_string())?
                .remove(0);
            http = http.use_preconfigured_tls(pinned_client_config(leaf));
            "https"
        }
    };
    let http = http.build().map_err(|e| e.to_string())?;
    let client = crate::client::SlamClient::with_client(http, format!("{scheme}://{addr}"));
    let health = client.health().await.map_err(|e| e.to_string())?;
    if health.status != "ok" {
        return Err(format!("status {}", health.status));
    }
    Ok(())
}
