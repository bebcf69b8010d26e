//! Who may do what: bearer tokens from a tokens file, each with a role and an owner; the
//! middleware that authenticates every request, checks its role and its rate; and the
//! [`Caller`] handlers read to scope what they touch to the caller's owner.
//!
//! # The tokens file (`--tokens FILE`)
//!
//! ```json
//! {"tokens": [
//!   {"token": "kJ3v…at least 16 characters…", "role": "write", "owner": "lab-a", "name": "rover-1"},
//!   {"sha256": "<64 hex digits of SHA-256(token)>", "role": "read", "owner": "lab-a"},
//!   {"token": "…", "role": "admin", "owner": "ops"}
//! ]}
//! ```
//!
//! A token is given either in clear (`token`) or as the hex SHA-256 of it (`sha256`), so the
//! file need not hold any secret. Only digests are kept in memory, and a presented token is
//! compared with every digest in constant time.
//!
//! # Roles
//!
//! - `read`: every `GET` (dashboards).
//! - `write`: `read` plus creating, feeding, importing and deleting sessions (robots).
//! - `admin`: `write` on every owner's sessions, and `/metrics`.
//!
//! `/healthz`, `/openapi.yaml` and the dashboard's page and assets need no token (they hold
//! no session data). A session belongs to the owner of the token that created it; any other
//! owner's request for it is answered 404 `session_not_found`, exactly as for an id that does
//! not exist, and listings show only the caller's sessions. Admins see all.
//!
//! # Query tokens
//!
//! Browsers cannot set headers on an `EventSource`, so `GET` requests may carry the token as
//! `?access_token=` (RFC 6750 §2.3) instead. It is taken off the URI before anything logs it,
//! but it can still end up in browser history and in the logs of proxies in front of the
//! server: use read tokens there. Other methods must use the header. Every parameter whose
//! name, decoded and in any case, is `access_token` (also with a `[…]` suffix:
//! `ACCESS_TOKEN`, `access%5Ftoken`, `access_token[]`) is removed from the URI, so a
//! misspelt token is never logged either; only a name that decodes to exactly
//! `access_token` is read as a token.
//!
//! Without a tokens file nothing is checked (every caller sees every session) and the server
//! serves loopback addresses only (see [`crate::server::bind`]).

use std::net::{IpAddr, SocketAddr};
use std::num::NonZeroU32;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::{header, request::Parts, HeaderValue, Method, StatusCode, Uri};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use subtle::{ConditionallySelectable, ConstantTimeEq};

use super::error::ApiError;
use super::AppState;
use crate::sessions::Scope;

/// Name of the query parameter that may carry a token on `GET`.
pub const QUERY_TOKEN: &str = "access_token";
/// Shortest token accepted in clear in a tokens file.
pub const MIN_TOKEN_LEN: usize = 16;
/// Longest owner name.
pub const MAX_OWNER_LEN: usize = 128;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Read sessions (dashboards).
    Read,
    /// Read, create, feed and delete sessions (robots).
    Write,
    /// Everything, on every owner's sessions.
    Admin,
}

/// One token, as kept in memory.
#[derive(Clone, PartialEq, Eq)]
struct Entry {
    /// SHA-256 of the token: all that is needed to recognise it.
    digest: [u8; 32],
    /// What it may do.
    role: Role,
    /// Whose sessions it acts on.
    owner: Arc<str>,
}

/// The tokens a server accepts.
#[derive(Clone, PartialEq, Eq)]
pub struct Tokens {
    entries: Vec<Entry>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens")
            .field("count", &self.entries.len())
            .finish_non_exhaustive()
    }
}

/// Why a tokens file was refused.
#[derive(Debug, thiserror::Error)]
pub enum TokensError {
    /// The file cannot be read.
    #[error("cannot read the tokens file {path}: {error}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The file is not a valid tokens document.
    #[error("tokens file: {0}")]
    Invalid(String),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDoc {
    tokens: Vec<FileEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileEntry {
    token: Option<String>,
    sha256: Option<String>,
    role: Role,
    owner: String,
    /// A label for the operator; not used by the server.
    #[allow(dead_code)]
    name: Option<String>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

fn parse_hex(s: &str) -> Option<[u8; 32]> {
    let b = s.as_bytes();
    if b.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, pair) in b.chunks(2).enumerate() {
        let hi = (pair[0] as char).to_digit(16)?;
        let lo = (pair[1] as char).to_digit(16)?;
        out[i] = (hi * 16 + lo) as u8;
    }
    Some(out)
}

impl Tokens {
    /// Reads and checks a tokens file.
    pub fn load(path: &Path) -> Result<Self, TokensError> {
        let text = std::fs::read_to_string(path).map_err(|error| TokensError::Read {
            path: path.display().to_string(),
            error,
        })?;
        Self::parse(&text)
    }

    /// Checks a tokens document (see the module docs).
    pub fn parse(text: &str) -> Result<Self, TokensError> {
        let bad = TokensError::Invalid;
        let doc: FileDoc = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        if doc.tokens.is_empty() {
            return Err(bad("`tokens` is empty".into()));
        }
        let mut entries: Vec<Entry> = Vec::with_capacity(doc.tokens.len());
        for (i, t) in doc.tokens.into_iter().enumerate() {
            let at = |m: &str| bad(format!("tokens[{i}]: {m}"));
            let digest = match (t.token, t.sha256) {
                (Some(tok), None) => {
                    if tok.len() < MIN_TOKEN_LEN {
                        return Err(at("a token needs at least 16 characters"));
                    }
                    if !tok.bytes().all(|b| b.is_ascii_graphic()) {
                        return Err(at("a token is printable ASCII without spaces"));
                    }
                    digest(&tok)
                }
                (None, Some(hex)) => {
                    parse_hex(&hex).ok_or_else(|| at("sha256: 64 hexadecimal digits"))?
                }
                _ => return Err(at("give exactly one of `token` and `sha256`")),
            };
            let owner = t.owner;
            if owner.is_empty()
                || owner.chars().count() > MAX_OWNER_LEN
                || owner.chars().any(char::is_control)
            {
                return Err(at("owner: 1 to 128 characters, no control characters"));
            }
            if entries.iter().any(|e| e.digest == digest) {
                return Err(at("the same token appears twice"));
            }
            entries.push(Entry {
                digest,
                role: t.role,
                owner: owner.into(),
            });
        }
        Ok(Self { entries })
    }

    /// How many tokens there are.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when there are none (a parsed file never is).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The index of the token `presented`, comparing with every entry in constant time.
    fn find(&self, presented: &str) -> Option<usize> {
        let d = digest(presented);
        let mut found = u64::MAX;
        for (i, e) in self.entries.iter().enumerate() {
            found = u64::conditional_select(&found, &(i as u64), e.digest.ct_eq(&d));
        }
        (found != u64::MAX).then_some(found as usize)
    }
}

/// Who is asking, as the middleware established it; handlers take it as an extractor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Caller {
    /// No tokens file: no identities, every session visible.
    Open,
    /// An authenticated token.
    Token {
        /// Its role.
        role: Role,
        /// Its owner.
        owner: Arc<str>,
    },
}

impl Caller {
    /// The sessions this caller may see.
    pub fn scope(&self) -> Scope {
        match self {
            Caller::Open
            | Caller::Token {
                role: Role::Admin, ..
            } => Scope::All,
            Caller::Token { owner, .. } => Scope::Owner(owner.to_string()),
        }
    }

    /// The owner of a session this caller creates.
    pub fn owner(&self) -> Option<String> {
        match self {
            Caller::Open => None,
            Caller::Token { owner, .. } => Some(owner.to_string()),
        }
    }

    /// The owner of a session this caller imports from a document naming `exported`: an admin
    /// (or an open server) keeps the document's owner, anyone else imports as themself.
    pub fn import_owner(&self, exported: Option<String>) -> Option<String> {
        match self {
            Caller::Open => exported,
            Caller::Token {
                role: Role::Admin,
                owner,
            } => exported.or_else(|| Some(owner.to_string())),
            Caller::Token { owner, .. } => Some(owner.to_string()),
        }
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        // The guard runs on every route; without it nobody is let in (fail closed).
        parts.extensions.get::<Caller>().cloned().ok_or_else(|| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "request reached a handler without passing the access guard",
            )
        })
    }
}

/// Requests allowed per key: a sustained rate and a burst.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RateLimit {
    /// Sustained requests per second.
    pub per_second: NonZeroU32,
    /// Requests that may come at once.
    pub burst: NonZeroU32,
}

/// What a rate is counted against.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum RateKey {
    /// A token (by its index in the file).
    Token(usize),
    /// Anonymous callers, by address.
    Peer(IpAddr),
    /// No address known (a router driven without a socket).
    Unknown,
}

/// Authentication and rate limiting in force.
#[derive(Debug, Clone, Default)]
pub struct Access {
    /// `None`: no tokens file, no authentication.
    pub tokens: Option<Arc<Tokens>>,
    /// `None`: no rate limit.
    limiter: Option<Arc<Limiter>>,
}

struct Limiter {
    rate: DefaultKeyedRateLimiter<RateKey>,
    /// Checks since start; every few thousand, idle keys are dropped so anonymous peers
    /// cannot grow the table without bound.
    checks: AtomicU64,
}

impl std::fmt::Debug for Limiter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Limiter").finish_non_exhaustive()
    }
}

impl Access {
    /// Authentication by `tokens` (none: open) and a per-key `rate` (none: unlimited).
    pub fn new(tokens: Option<Arc<Tokens>>, rate: Option<RateLimit>) -> Self {
        let limiter = rate.map(|r| {
            Arc::new(Limiter {
                rate: DefaultKeyedRateLimiter::keyed(
                    Quota::per_second(r.per_second).allow_burst(r.burst),
                ),
                checks: AtomicU64::new(0),
            })
        });
        Self { tokens, limiter }
    }

    /// Whether tokens are required.
    pub fn enabled(&self) -> bool {
        self.tokens.is_some()
    }

    /// `Err(seconds to wait)` when `key` is over its rate.
    fn check_rate(&self, key: &RateKey) -> Result<(), u64> {
        let Some(l) = &self.limiter else {
            return Ok(());
        };
        if l.checks.fetch_add(1, Ordering::Relaxed) % 4096 == 4095 {
            l.rate.retain_recent();
            l.rate.shrink_to_fit();
        }
        l.rate.check_key(key).map_err(|not_until| {
            let wait = not_until.wait_time_from(DefaultClock::default().now());
            wait.as_secs() + u64::from(wait.subsec_nanos() > 0)
        })
    }
}

/// A token taken off the query string by [`lift_query_token`].
#[derive(Debug, Clone)]
struct QueryToken(String);

/// Outermost layer: takes `?access_token=` (under any spelling, see `split_query_token`)
/// off the URI and keeps the token in the request, so no log, trace or query extractor ever
/// sees it.
pub async fn lift_query_token(mut req: Request, next: Next) -> Response {
    if let Some((uri, token)) = split_query_token(req.uri()) {
        *req.uri_mut() = uri;
        if let Some(token) = token {
            req.extensions_mut().insert(QueryToken(token));
        }
    }
    next.run(req).await
}

/// Whether a query parameter's name is a spelling of [`QUERY_TOKEN`] that might carry a
/// secret: decoded, in any case, with any `[…]` suffix (`ACCESS_TOKEN`, `access%5Ftoken`,
/// `access_token[]`). Every such parameter is removed before anything logs the URI.
fn is_token_name(decoded: &str) -> bool {
    let base = decoded.split('[').next().unwrap_or_default();
    base.trim().eq_ignore_ascii_case(QUERY_TOKEN)
}

/// The URI without any parameter named like [`QUERY_TOKEN`] ([`is_token_name`]), and the
/// token: the value of the first parameter whose decoded name is exactly `access_token`.
/// Other spellings are removed but not honoured (one name is accepted, as documented; a
/// client misspelling it gets a 401 rather than a silently different rule). `None` when the
/// query holds no such parameter (the URI is left as it is).
fn split_query_token(uri: &Uri) -> Option<(Uri, Option<String>)> {
    let query = uri.query()?;
    let mut token = None;
    let mut found = false;
    let rest: Vec<&str> = query
        .split('&')
        .filter(|pair| {
            let Some((name, value)) = form_urlencoded::parse(pair.as_bytes()).next() else {
                return true;
            };
            if !is_token_name(&name) {
                return true;
            }
            found = true;
            if token.is_none() && name == QUERY_TOKEN {
                token = Some(value.into_owned());
            }
            false
        })
        .collect();
    if !found {
        return None;
    }
    let path = uri.path();
    let pq = if rest.is_empty() {
        path.to_string()
    } else {
        format!("{path}?{}", rest.join("&"))
    };
    let mut parts = uri.clone().into_parts();
    parts.path_and_query = Some(pq.parse().ok()?);
    Some((Uri::from_parts(parts).ok()?, token))
}

/// Routes anyone may read: no session data behind them.
fn is_public(path: &str) -> bool {
    matches!(path, "/healthz" | "/openapi.yaml") || super::dashboard::is_asset(path)
}

fn challenge(error: Option<&str>) -> HeaderValue {
    let v = match error {
        None => "Bearer realm=\"slamd\"".to_string(),
        Some(e) => format!("Bearer realm=\"slamd\", error=\"{e}\""),
    };
    HeaderValue::from_str(&v).unwrap_or(HeaderValue::from_static("Bearer"))
}

fn refuse(status: StatusCode, code: &'static str, detail: &str, www: Option<&str>) -> Response {
    let mut res = ApiError::new(status, code, detail).into_response();
    if status == StatusCode::UNAUTHORIZED || status == StatusCode::FORBIDDEN {
        res.headers_mut()
            .insert(header::WWW_AUTHENTICATE, challenge(www));
    }
    res
}

/// The bearer token of a request: the `Authorization` header, else (on `GET`/`HEAD`) the
/// lifted query token. `Err` for a header that is not `Bearer`.
fn presented(req: &Request) -> Result<Option<String>, &'static str> {
    if let Some(h) = req.headers().get(header::AUTHORIZATION) {
        let v = h
            .to_str()
            .map_err(|_| "the Authorization header is not ASCII")?;
        let (scheme, token) = v
            .split_once(' ')
            .ok_or("use `Authorization: Bearer TOKEN`")?;
        if !scheme.eq_ignore_ascii_case("bearer") {
            return Err("use `Authorization: Bearer TOKEN`");
        }
        return Ok(Some(token.trim().to_string()));
    }
    match req.extensions().get::<QueryToken>() {
        Some(_) if !matches!(*req.method(), Method::GET | Method::HEAD) => {
            Err("?access_token= is accepted on GET only; send `Authorization: Bearer TOKEN`")
        }
        Some(QueryToken(t)) => Ok(Some(t.clone())),
        None => Ok(None),
    }
}

/// The caller's credentials as an `Authorization` value, however they were presented (the
/// header, or `?access_token=` lifted off the query): what a request forwarded to another
/// node carries (never a credential of the node's own).
pub(crate) fn credentials(
    headers: &axum::http::HeaderMap,
    extensions: &axum::http::Extensions,
) -> Option<HeaderValue> {
    if let Some(h) = headers.get(header::AUTHORIZATION) {
        return Some(h.clone());
    }
    extensions
        .get::<QueryToken>()
        .and_then(|QueryToken(t)| HeaderValue::from_str(&format!("Bearer {t}")).ok())
        .map(|mut v| {
            v.set_sensitive(true);
            v
        })
}

/// The role a request needs.
fn needed(method: &Method, path: &str) -> Role {
    if path == "/metrics" || path.starts_with("/v1/admin/") {
        Role::Admin
    } else if matches!(*method, Method::GET | Method::HEAD) {
        Role::Read
    } else {
        Role::Write
    }
}

/// The access guard: authenticates, rate-limits (per token; anonymous callers per address),
/// checks the role and hands the [`Caller`] to the handlers.
pub async fn guard(State(app): State<AppState>, mut req: Request, next: Next) -> Response {
    let access = &app.access;
    // CORS preflights carry no credentials; the CORS layer answers them.
    if req.method() == Method::OPTIONS {
        return next.run(req).await;
    }
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or(RateKey::Unknown, |c| RateKey::Peer(c.0.ip()));
    let path = req.uri().path().to_string();
    let (caller, key, refusal) = match &access.tokens {
        None => (Caller::Open, peer, None),
        Some(tokens) => match presented(&req) {
            Err(why) => (Caller::Open, peer, Some((why, "invalid_request"))),
            Ok(None) => (
                Caller::Open,
                peer,
                Some(("this server needs a bearer token", "")),
            ),
            Ok(Some(t)) => match tokens.find(&t) {
                Some(i) => {
                    let e = &tokens.entries[i];
                    let caller = Caller::Token {
                        role: e.role,
                        owner: e.owner.clone(),
                    };
                    (caller, RateKey::Token(i), None)
                }
                None => (
                    Caller::Open,
                    peer,
                    Some(("the token is not known", "invalid_token")),
                ),
            },
        },
    };
    if let Err(secs) = access.check_rate(&key) {
        let mut res = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            format!("too many requests; retry in {secs} s"),
        )
        .into_response();
        res.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from(secs.max(1)));
        return res;
    }
    match refusal {
        // Public routes serve anyone, even with a stale token.
        Some(_) if is_public(&path) => {}
        Some((why, error)) => {
            let error = (!error.is_empty()).then_some(error);
            return refuse(StatusCode::UNAUTHORIZED, "unauthorized", why, error);
        }
        None => {}
    }
    if let Caller::Token { role, .. } = &caller {
        let need = needed(req.method(), &path);
        if *role < need && !is_public(&path) {
            let detail = format!("this request needs a {need:?} token").to_lowercase();
            return refuse(
                StatusCode::FORBIDDEN,
                "forbidden",
                &detail,
                Some("insufficient_scope"),
            );
        }
    }
    req.extensions_mut().insert(caller);
    next.run(req).await
}

/// The first token of `role` given in clear in a tokens document (digests cannot be sent):
/// what `slamd demo` posts, or links a dashboard, with.
pub fn clear_token(text: &str, role: Role) -> Option<String> {
    let doc: FileDoc = serde_json::from_str(text).ok()?;
    doc.tokens
        .into_iter()
        .find(|t| t.role == role && t.token.is_some())
        .and_then(|t| t.token)
}

/// Creates a tokens file at `path` (it must not exist; mode 0600 on Unix) with one random
/// `admin` token (owner `admin`) and a `write` and a `read` token of owner `default`, 48 hex
/// digits of the OS's random source each; returns the admin token.
pub fn generate_tokens_file(path: &Path) -> std::io::Result<String> {
    use rand::RngCore;
    use std::io::Write;
    let secret = |role: &str| {
        let mut b = [0u8; 24];
        rand::rngs::OsRng.fill_bytes(&mut b);
        let hex: String = b.iter().map(|x| format!("{x:02x}")).collect();
        format!("slamd-{role}-{hex}")
    };
    let (admin, write, read) = (secret("admin"), secret("write"), secret("read"));
    let doc = serde_json::json!({"tokens": [
        {"token": admin, "role": "admin", "owner": "admin", "name": "generated at first start"},
        {"token": write, "role": "write", "owner": "default", "name": "generated: robots"},
        {"token": read, "role": "read", "owner": "default", "name": "generated: dashboards"},
    ]});
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let mut f = opts.open(path)?;
    f.write_all(serde_json::to_string_pretty(&doc)?.as_bytes())?;
    f.write_all(b"\n")?;
    f.sync_all()?;
    Ok(admin)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"{"tokens": [
        {"token": "write-token-aaaaaaaa", "role": "write", "owner": "a", "name": "rover"},
        {"sha256": "REPLACE", "role": "read", "owner": "b"}
    ]}"#;

    fn hex(d: [u8; 32]) -> String {
        d.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn tokens_file_in_clear_or_as_digest() {
        let text = FILE.replace("REPLACE", &hex(digest("read-token-bbbbbbbbb")));
        let t = Tokens::parse(&text).expect("valid");
        assert_eq!(t.find("write-token-aaaaaaaa"), Some(0));
        assert_eq!(t.find("read-token-bbbbbbbbb"), Some(1));
        assert_eq!(t.find("read-token-bbbbbbbbc"), None);
        assert_eq!(t.find(""), None);
        assert_eq!(t.entries[1].role, Role::Read);
        assert_eq!(&*t.entries[1].owner, "b");
    }

    #[test]
    fn tokens_file_refusals() {
        let bad = [
            r#"{"tokens": []}"#,
            r#"{"tokens": [{"token": "short", "role": "read", "owner": "a"}]}"#,
            r#"{"tokens": [{"token": "with space inside it!", "role": "read", "owner": "a"}]}"#,
            r#"{"tokens": [{"sha256": "abc", "role": "read", "owner": "a"}]}"#,
            r#"{"tokens": [{"token": "aaaaaaaaaaaaaaaaaa", "role": "root", "owner": "a"}]}"#,
            r#"{"tokens": [{"token": "aaaaaaaaaaaaaaaaaa", "role": "read", "owner": ""}]}"#,
            r#"{"tokens": [{"role": "read", "owner": "a"}]}"#,
            r#"{"tokens": [{"token": "aaaaaaaaaaaaaaaaaa", "role": "read", "owner": "a", "extra": 1}]}"#,
            r#"{"tokens": [{"token": "aaaaaaaaaaaaaaaaaa", "role": "read", "owner": "a"},
                           {"token": "aaaaaaaaaaaaaaaaaa", "role": "write", "owner": "b"}]}"#,
        ];
        for b in bad {
            assert!(Tokens::parse(b).is_err(), "accepted {b}");
        }
    }

    #[test]
    fn query_token_is_lifted_and_decoded() {
        let uri: Uri = "/v1/sessions/x/pose?format=ros&access_token=a%2Bb&x=1"
            .parse()
            .unwrap();
        let (rest, tok) = split_query_token(&uri).expect("found");
        assert_eq!(tok.as_deref(), Some("a+b"));
        assert_eq!(rest.to_string(), "/v1/sessions/x/pose?format=ros&x=1");
        let uri: Uri = "/v1/sessions?access_token=abc".parse().unwrap();
        let (rest, tok) = split_query_token(&uri).expect("found");
        assert_eq!(
            (rest.to_string().as_str(), tok.as_deref()),
            ("/v1/sessions", Some("abc"))
        );
        assert!(split_query_token(&"/v1/sessions?format=x".parse().unwrap()).is_none());
    }

    #[test]
    fn every_spelling_of_the_token_name_is_removed() {
        let uri: Uri = "/v1/sessions?ACCESS_TOKEN=s1&x=1&access_token%5B%5D=s2&access%5Ftoken=s3\
                        &access_token[0]=s4&Access_Token=s5&access+token=keep&access_tokens=keep"
            .parse()
            .unwrap();
        let (rest, tok) = split_query_token(&uri).expect("found");
        assert_eq!(
            rest.to_string(),
            "/v1/sessions?x=1&access+token=keep&access_tokens=keep"
        );
        // `access%5Ftoken` decodes to exactly `access_token`: honoured; the others are not.
        assert_eq!(tok.as_deref(), Some("s3"));
        let (rest, tok) = split_query_token(&"/a?access_token[]=s".parse().unwrap()).unwrap();
        assert_eq!((rest.to_string().as_str(), tok), ("/a", None));
    }

    #[test]
    fn scopes_by_role() {
        let a = Caller::Token {
            role: Role::Write,
            owner: "a".into(),
        };
        assert!(a.scope().sees(Some("a")));
        assert!(!a.scope().sees(Some("b")));
        assert!(!a.scope().sees(None));
        let admin = Caller::Token {
            role: Role::Admin,
            owner: "ops".into(),
        };
        assert!(admin.scope().sees(Some("b")) && admin.scope().sees(None));
        assert_eq!(a.import_owner(Some("b".into())), Some("a".into()));
        assert_eq!(admin.import_owner(Some("b".into())), Some("b".into()));
        assert_eq!(Caller::Open.import_owner(None), None);
    }
}
