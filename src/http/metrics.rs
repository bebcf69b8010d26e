//! Request counts and latency histograms per route, and the Prometheus text exposition of
//! those plus the sessions layer's counters. Hand-written: a handful of families does not
//! justify a metrics framework.
//!
//! Every label value comes from a closed set, so no client can grow the exposition: `method`
//! is a standard method or `other` ([`method_label`]), `route` a route template or
//! `unmatched` (unknown paths, and requests refused before routing: `Host`/`Origin` policy,
//! authentication, rate limit), `status` a status code.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::Method;
use axum::middleware::Next;
use axum::response::Response;

use crate::sessions::Registry;

/// Upper bounds of the latency histogram [s].
const BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

#[derive(Debug, Default, Clone)]
struct Histogram {
    /// Non-cumulative counts per bucket, plus one for +Inf.
    counts: [u64; BUCKETS.len() + 1],
    sum: f64,
    count: u64,
}

/// One method of one route: responses by status, and latency.
#[derive(Debug)]
struct PerMethod {
    method: &'static str,
    /// (status, count), in first-seen order (a route answers a handful of statuses).
    statuses: Vec<(u16, u64)>,
    latency: Histogram,
}

/// Per-route request metrics. Recording a request allocates nothing once its route and
/// method have been seen: the route is looked up by `&str`, methods and statuses are short
/// vectors. (This layer runs on every request; it showed in profiles of small batches.)
#[derive(Debug, Default)]
pub struct HttpMetrics {
    /// Route template → its methods.
    routes: Mutex<BTreeMap<String, Vec<PerMethod>>>,
}

/// The route template, carried from the inner route layer to the outer metrics layer.
#[derive(Debug, Clone)]
pub struct RouteLabel(pub MatchedPath);

/// Inner layer (on routes): copies the matched route template onto the response.
pub async fn label_route(path: Option<MatchedPath>, req: Request, next: Next) -> Response {
    let mut res = next.run(req).await;
    if let Some(p) = path {
        res.extensions_mut().insert(RouteLabel(p));
    }
    res
}

/// The `method` label: the method's name if it is a standard one, else `other` (a method is
/// any token a client makes up).
pub fn method_label(m: &Method) -> &'static str {
    match *m {
        Method::GET => "GET",
        Method::HEAD => "HEAD",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::DELETE => "DELETE",
        Method::PATCH => "PATCH",
        Method::OPTIONS => "OPTIONS",
        Method::CONNECT => "CONNECT",
        Method::TRACE => "TRACE",
        _ => "other",
    }
}

/// Outer layer: records every response, including 404s, 413s, timeouts and refusals.
pub async fn track(State(m): State<Arc<HttpMetrics>>, req: Request, next: Next) -> Response {
    let method = method_label(req.method());
    let t0 = Instant::now();
    let res = next.run(req).await;
    let secs = t0.elapsed().as_secs_f64();
    let route = res
        .extensions()
        .get::<RouteLabel>()
        .map_or("unmatched", |r| r.0.as_str());
    m.record(method, route, res.status().as_u16(), secs);
    res
}

impl HttpMetrics {
    fn record(&self, method: &'static str, route: &str, status: u16, secs: f64) {
        let mut routes = self.routes.lock().unwrap_or_else(PoisonError::into_inner);
        let methods = match routes.get_mut(route) {
            Some(m) => m,
            None => routes.entry(route.to_string()).or_default(),
        };
        let i = match methods.iter().position(|m| m.method == method) {
            Some(i) => i,
            None => {
                methods.push(PerMethod {
                    method,
                    statuses: Vec::new(),
                    latency: Histogram::default(),
                });
                methods.len() - 1
            }
        };
        let m = &mut methods[i];
        match m.statuses.iter_mut().find(|(s, _)| *s == status) {
            Some((_, n)) => *n += 1,
            None => m.statuses.push((status, 1)),
        }
        let h = &mut m.latency;
        let b = BUCKETS
            .iter()
            .position(|&u| secs <= u)
            .unwrap_or(BUCKETS.len());
        h.counts[b] += 1;
        h.sum += secs;
        h.count += 1;
    }

    /// The Prometheus text exposition (format 0.0.4).
    pub fn render(&self, registry: &Registry) -> String {
        let mut o = String::new();
        let c = registry.counters();
        let gauge = |o: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        };
        gauge(
            &mut o,
            "slamd_sessions",
            "Live sessions.",
            registry.len() as u64,
        );
        gauge(
            &mut o,
            "slamd_memory_budget_used_bytes",
            "Bytes of session state and large reads counted against --max-memory.",
            c.memory.used(),
        );
        gauge(
            &mut o,
            "slamd_memory_budget_limit_bytes",
            "The memory budget (--max-memory).",
            c.memory.limit(),
        );
        let counters = [
            (
                "slamd_sessions_created_total",
                "Sessions created.",
                &c.sessions_created,
            ),
            (
                "slamd_sessions_deleted_total",
                "Sessions deleted.",
                &c.sessions_deleted,
            ),
            ("slamd_batches_total", "Batches accepted.", &c.batches),
            (
                "slamd_batches_refused_total",
                "Batches refused by validation.",
                &c.batches_refused,
            ),
            (
                "slamd_steps_applied_total",
                "Steps applied.",
                &c.steps_applied,
            ),
            (
                "slamd_steps_duplicate_total",
                "Steps skipped as duplicates.",
                &c.steps_duplicate,
            ),
            (
                "slamd_sightings_over_budget_total",
                "Sightings left ambiguous (reason association_budget) because their step's association work budget ran out; also counted in slamd_sightings_total{status=\"ambiguous\"}.",
                &c.sightings_over_budget,
            ),
        ];
        for (name, help, v) in counters {
            let v = v.load(Ordering::Relaxed);
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
        let _ = writeln!(
            o,
            "# HELP slamd_sightings_total Sightings by outcome.\n# TYPE slamd_sightings_total counter"
        );
        for (status, v) in [
            ("updated", &c.sightings_updated),
            ("created", &c.sightings_created),
            ("provisional", &c.sightings_provisional),
            ("rejected", &c.sightings_rejected),
            ("ambiguous", &c.sightings_ambiguous),
        ] {
            let _ = writeln!(
                o,
                "slamd_sightings_total{{status=\"{status}\"}} {}",
                v.load(Ordering::Relaxed)
            );
        }
        render_store(&mut o, registry);
        self.render_http(&mut o);
        o
    }

    fn render_http(&self, o: &mut String) {
        // Copied out so the lock is not held while formatting; sorted for stable output.
        let mut requests = Vec::new();
        let mut latency = Vec::new();
        for (route, methods) in self
            .routes
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .iter()
        {
            for m in methods {
                for &(status, n) in &m.statuses {
                    requests.push((m.method, route.clone(), status, n));
                }
                latency.push((m.method, route.clone(), m.latency.clone()));
            }
        }
        requests.sort();
        latency.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
        let _ = writeln!(
            o,
            "# HELP slamd_http_requests_total HTTP requests by route and status.\n# TYPE slamd_http_requests_total counter"
        );
        for (m, r, s, v) in &requests {
            let _ = writeln!(
                o,
                "slamd_http_requests_total{{method=\"{m}\",route=\"{r}\",status=\"{s}\"}} {v}"
            );
        }
        let name = "slamd_http_request_duration_seconds";
        let _ = writeln!(
            o,
            "# HELP {name} HTTP request latency.\n# TYPE {name} histogram"
        );
        for (m, r, h) in &latency {
            let mut cum = 0;
            for (i, n) in h.counts.iter().enumerate() {
                cum += n;
                let le = BUCKETS
                    .get(i)
                    .map_or_else(|| "+Inf".to_string(), |b| b.to_string());
                let _ = writeln!(
                    o,
                    "{name}_bucket{{method=\"{m}\",route=\"{r}\",le=\"{le}\"}} {cum}"
                );
            }
            let _ = writeln!(o, "{name}_sum{{method=\"{m}\",route=\"{r}\"}} {}", h.sum);
            let _ = writeln!(
                o,
                "{name}_count{{method=\"{m}\",route=\"{r}\"}} {}",
                h.count
            );
        }
    }
}

/// The store's part of the exposition: what recovery found at start, the store's counters, and
/// a shared store's reachability and leases.
fn render_store(o: &mut String, registry: &Registry) {
    if let Some(r) = registry.recovery() {
        for (name, help, v) in [
            (
                "slamd_recovery_sessions_failed",
                "Sessions that could not be recovered at start (listed under `failed` in GET /v1/sessions).",
                r.failed as u64,
            ),
            (
                "slamd_recovery_sessions_short",
                "Sessions that came back at start with fewer batches than were acknowledged (os durability; listed under `recovered_short` in GET /v1/sessions).",
                r.short.len() as u64,
            ),
            (
                "slamd_recovery_batches_lost",
                "Acknowledged batches those sessions lost.",
                r.short.iter().map(|s| s.batches_lost()).sum(),
            ),
            (
                "slamd_recovery_sessions_lost",
                "Acknowledged sessions the database had lost at start (os durability; with fsync the start stops).",
                r.lost.len() as u64,
            ),
        ] {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
    }
    if let Some(store) = registry.store() {
        let sc = store.counters();
        for (name, help, v) in [
            (
                "slamd_store_commits_total",
                "Durable commits: SQLite transactions, and journal syncs with fsync durability (each sync shared by every batch written since the previous one).",
                &sc.commits,
            ),
            (
                "slamd_store_commands_total",
                "Store commands committed (batches, checkpoints, creations, deletions); commands per commit is the group-commit factor.",
                &sc.commands,
            ),
            (
                "slamd_store_failures_total",
                "Store commands that failed (disk full, I/O errors).",
                &sc.failures,
            ),
            (
                "slamd_store_journal_appends_total",
                "Batches written to the journal (on the request's own worker).",
                &sc.journal_appends,
            ),
            (
                "slamd_store_wal_checkpoints_total",
                "SQLite WAL checkpoints run by the housekeeping thread.",
                &sc.wal_checkpoints,
            ),
            (
                "slamd_store_log_truncated_total",
                "Log records dropped with their journal segments once no session needed them.",
                &sc.log_truncated,
            ),
        ] {
            let v = v.load(Ordering::Relaxed);
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
    }
    if let Some(store) = registry.durable_store().filter(|s| s.shared()) {
        let h = store.health();
        for (name, help, v) in [
            (
                "slamd_store_reachable",
                "1 when the last operation on the shared store (PostgreSQL) reached it, 0 when it did not.",
                u64::from(h.reachable),
            ),
            (
                "slamd_store_sessions_owned",
                "Sessions this node holds the lease of (shared store).",
                h.owned as u64,
            ),
        ] {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
    }
}
