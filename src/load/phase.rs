//! One measured phase: sessions opened and warmed up, request tasks and pollers run to the
//! duration or request budget, the tallies merged.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use reqwest::{header, Method, StatusCode};
use tokio::sync::watch;
use tokio::task::JoinSet;
use tokio::time::Instant;

use crate::client::{problem, ClientError, SlamClient};

use super::*;

/// What one request-issuing task measured.
#[derive(Debug, Default)]
struct Tally {
    /// Per successful request [µs].
    micros: Vec<u32>,
    /// Failed requests.
    errors: u64,
    /// The first failure.
    first_error: Option<String>,
}

impl Tally {
    fn fail(&mut self, e: impl ToString) {
        self.errors += 1;
        self.first_error.get_or_insert_with(|| e.to_string());
    }

    fn merge(&mut self, other: Tally) {
        self.micros.extend(other.micros);
        self.errors += other.errors;
        if self.first_error.is_none() {
            self.first_error = other.first_error;
        }
    }
}

fn micros(d: Duration) -> u32 {
    u32::try_from(d.as_micros()).unwrap_or(u32::MAX)
}

/// One phase to run.
#[derive(Debug, Clone)]
pub(super) struct Phase {
    /// Route family.
    pub(super) mode: Mode,
    /// Open-loop total rate.
    pub(super) rate: Option<f64>,
    /// Dashboards.
    pub(super) pollers: usize,
    /// One Foxglove subscriber per session on this endpoint, while the phase runs.
    pub(super) foxglove: Option<std::net::SocketAddr>,
}

impl Phase {
    fn name(&self, hz: f64) -> String {
        let mut name = match self.mode {
            Mode::Echo => "echo".to_string(),
            Mode::Stack => "stack (404, no session)".to_string(),
            _ => "ingest".to_string(),
        };
        if let Some(r) = self.rate {
            let _ = write!(name, " @ {r:.0}/s");
        }
        if self.pollers > 0 {
            let _ = write!(name, " + {}×{hz} Hz polls", self.pollers);
        }
        name
    }
}

/// The workload (simulated off the async workers) and the HTTP client every phase shares.
pub(super) async fn prepare(
    options: &LoadOptions,
) -> Result<(Arc<Workload>, reqwest::Client), LoadError> {
    let landmarks = options.landmarks;
    let workload = Arc::new(
        tokio::task::spawn_blocking(move || Workload::new(landmarks))
            .await
            .map_err(|e| std::io::Error::other(e.to_string()))??,
    );
    // Large pools: every session keeps its connection, as a robot would.
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(options.sessions + 16)
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(ClientError::from)?;
    Ok((workload, http))
}

/// Creates the phase's sessions (ingest) and warms them up, runs the request tasks and the
/// pollers until the duration or the request budget is spent, then verifies and cleans up.
pub(super) async fn run_phase(
    client: &SlamClient,
    workload: &Arc<Workload>,
    options: &LoadOptions,
    phase: &Phase,
) -> Result<PhaseReport, LoadError> {
    let ingest = phase.mode == Mode::Ingest;
    let ids = if ingest {
        open_sessions(client, workload, options.sessions).await?
    } else {
        // Nil UUIDs: never a live session's id, so the stack phase always ends in a 404.
        vec![uuid::Uuid::nil().to_string(); options.sessions]
    };

    let (stop_polls, mut pollers) = spawn_pollers(client, &ids, options, phase);
    let subscribers = match phase.foxglove {
        Some(addr) => Some(super::foxglove::Subscribers::start(addr, &ids).await?),
        None => None,
    };

    let budget = Arc::new(AtomicU64::new(options.requests.unwrap_or(u64::MAX)));
    let cpu_before = process_cpu_seconds();
    let start = Instant::now();
    let mut workers = spawn_posters(client, workload, options, phase, &ids, start, &budget);
    let mut tally = Tally::default();
    while let Some(done) = workers.join_next().await {
        tally.merge(done.map_err(|e| std::io::Error::other(e.to_string()))?);
    }
    let seconds = start.elapsed().as_secs_f64();
    let cpu_seconds = process_cpu_seconds()
        .zip(cpu_before)
        .map(|(after, before)| after - before);
    stop_polls.send_replace(true);
    let foxglove_messages = match subscribers {
        Some(s) => Some(s.stop().await),
        None => None,
    };
    let mut polls = Tally::default();
    let (mut fresh, mut not_modified) = (0, 0);
    while let Some(done) = pollers.join_next().await {
        let (t, f, n) = done.map_err(|e| std::io::Error::other(e.to_string()))?;
        polls.merge(t);
        fresh += f;
        not_modified += n;
    }

    let ok = tally.micros.len() as u64;
    let mut report = PhaseReport {
        name: phase.name(options.poll_hz),
        mode: phase.mode,
        target_rate: phase.rate,
        seconds,
        requests: ok,
        errors: tally.errors,
        first_error: tally.first_error.take(),
        requests_per_s: ok as f64 / seconds,
        steps_per_s: (ok * options.steps_per_batch as u64) as f64 / seconds,
        latency_ms: Latency::of(&mut tally.micros),
        polls: (phase.pollers > 0).then(|| PollReport {
            pollers: phase.pollers,
            hz: options.poll_hz,
            fresh,
            not_modified,
            errors: polls.errors,
            per_s: (fresh + not_modified) as f64 / seconds,
            latency_ms: Latency::of(&mut polls.micros),
        }),
        cpu_seconds,
        cpu_us_per_request: cpu_seconds
            .map(|c| 1e6 * c / (ok + fresh + not_modified).max(1) as f64),
        server_steps: None,
        verified: None,
        landmarks_mean: None,
        foxglove_messages,
    };
    if ingest {
        let expected =
            workload.warmup.len() as u64 * ids.len() as u64 + ok * options.steps_per_batch as u64;
        verify_and_close(client, &ids, expected, tally.errors == 0, &mut report).await?;
    }
    Ok(report)
}

/// One open- or closed-loop poster per session, each posting the phase's requests until the
/// deadline or the shared request budget is spent.
fn spawn_posters(
    client: &SlamClient,
    workload: &Arc<Workload>,
    options: &LoadOptions,
    phase: &Phase,
    ids: &[String],
    start: Instant,
    budget: &Arc<AtomicU64>,
) -> JoinSet<Tally> {
    let deadline = start + options.duration;
    let mut workers = JoinSet::new();
    for (i, id) in ids.iter().enumerate() {
        let (path, expect) = match phase.mode {
            Mode::Echo => (format!("/bench/echo/{id}"), StatusCode::OK),
            Mode::Stack => (format!("/v1/sessions/{id}/steps"), StatusCode::NOT_FOUND),
            _ => (format!("/v1/sessions/{id}/steps"), StatusCode::OK),
        };
        // Open loop: each session's share of the rate, sessions staggered over one interval.
        let schedule = phase.rate.map(|r| {
            let interval = Duration::from_secs_f64(options.sessions as f64 / r);
            (
                start + interval.mul_f64(i as f64 / options.sessions as f64),
                interval,
            )
        });
        workers.spawn(post_loop(Poster {
            client: client.clone(),
            path,
            expect,
            workload: workload.clone(),
            per_batch: options.steps_per_batch,
            deadline,
            schedule,
            budget: budget.clone(),
        }));
    }
    workers
}

/// Starts `phase.pollers` dashboards on every session's map, spread over the poll period;
/// they run until the sender is set.
fn spawn_pollers(
    client: &SlamClient,
    ids: &[String],
    options: &LoadOptions,
    phase: &Phase,
) -> (watch::Sender<bool>, JoinSet<(Tally, u64, u64)>) {
    let (stop_polls, polls_stopped) = watch::channel(false);
    let mut pollers = JoinSet::new();
    let poll_client = SlamClient::new(client.base_url());
    for p in 0..phase.pollers {
        for (i, id) in ids.iter().enumerate() {
            // Spread the polls over the period instead of firing them all at once.
            let phase_offset = (p * ids.len() + i) as f64 / (phase.pollers * ids.len()) as f64;
            pollers.spawn(poll(
                poll_client.clone(),
                format!("/v1/sessions/{id}/map"),
                options.poll_hz,
                phase_offset,
                polls_stopped.clone(),
            ));
        }
    }
    (stop_polls, pollers)
}

/// An ingest phase's check: the server applied `expected` steps (checked exactly only when no
/// request failed: a failed one may or may not have been applied, a timeout after the server
/// took it), and the mean map size; then its sessions are deleted.
async fn verify_and_close(
    client: &SlamClient,
    ids: &[String],
    expected: u64,
    error_free: bool,
    report: &mut PhaseReport,
) -> Result<(), LoadError> {
    let mut applied = 0;
    let mut landmarks = 0;
    for id in ids {
        let stats = client.get_stats(id).await?;
        applied += stats.steps_applied;
        landmarks += stats.landmarks;
    }
    report.server_steps = Some(applied);
    report.verified = Some(error_free && applied == expected);
    report.landmarks_mean = Some(landmarks as f64 / ids.len() as f64);
    for id in ids {
        client.delete_session(id).await?;
    }
    Ok(())
}

/// User plus system CPU time of this process so far [s], from `/proc/self/stat` (fields 14
/// and 15, in USER_HZ = 100 ticks per second on every Linux ABI); `None` elsewhere.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) may contain spaces; fields after it are space-separated.
    let rest = &stat[stat.rfind(')')? + 2..];
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / 100.0)
}

/// Creates `n` sessions for the workload and posts each its warm-up lap.
async fn open_sessions(
    client: &SlamClient,
    workload: &Arc<Workload>,
    n: usize,
) -> Result<Vec<String>, LoadError> {
    let mut tasks = JoinSet::new();
    for _ in 0..n {
        let (client, workload) = (client.clone(), workload.clone());
        tasks.spawn(async move {
            let id = client.create_session(&workload.config).await?.id;
            client.post_steps(&id, &workload.warmup).await?;
            Ok::<_, LoadError>(id)
        });
    }
    let mut ids = Vec::with_capacity(n);
    while let Some(done) = tasks.join_next().await {
        ids.push(done.map_err(|e| std::io::Error::other(e.to_string()))??);
    }
    Ok(ids)
}

/// What one session's request task needs.
struct Poster {
    /// Pooled connections.
    client: SlamClient,
    /// The route.
    path: String,
    /// The status a request should get (404 for the stack phase).
    expect: StatusCode,
    /// The bodies.
    workload: Arc<Workload>,
    /// Steps per request.
    per_batch: usize,
    /// No request is sent at or after it.
    deadline: Instant,
    /// Open loop: first send and interval.
    schedule: Option<(Instant, Duration)>,
    /// Requests left for the whole phase.
    budget: Arc<AtomicU64>,
}

/// One session's requests, one at a time: back to back (closed loop), or at the times of
/// `schedule` (first send, interval).
async fn post_loop(p: Poster) -> Tally {
    let Poster {
        client,
        path,
        expect,
        workload,
        per_batch,
        deadline,
        schedule,
        budget,
    } = p;
    let mut tally = Tally::default();
    let mut next = schedule.map(|s| s.0);
    let mut k = 0u64;
    loop {
        let due = match (next, schedule) {
            (Some(t), Some((_, interval))) => {
                next = Some(t + interval);
                t
            }
            _ => Instant::now(),
        };
        if due >= deadline || Instant::now() >= deadline {
            break;
        }
        let take = budget.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| b.checked_sub(1));
        if take.is_err() {
            break;
        }
        // Behind schedule (the previous request overran its slot): charge the wait from the
        // scheduled time, as the server caused it. Ahead: charge from the actual send, since
        // the timer's own lateness (tokio's wheel ticks in milliseconds) is the client's.
        let behind = Instant::now() >= due;
        tokio::time::sleep_until(due).await;
        let since = if behind { due } else { Instant::now() };
        let body = workload.body(k, per_batch);
        k += 1;
        let sent = client
            .request(Method::POST, &path)
            .header(header::CONTENT_TYPE, "application/json")
            .body(body)
            .send()
            .await;
        match sent {
            Ok(res) if res.status() == expect => match res.bytes().await {
                Ok(_) => tally.micros.push(micros(since.elapsed())),
                Err(e) => tally.fail(e),
            },
            Ok(res) => tally.fail(problem(res).await),
            Err(e) => tally.fail(e),
        }
    }
    tally
}

/// One dashboard's polling of one map at `hz` with `If-None-Match`, starting `offset` of a
/// period late, until `stop`. Returns latencies and the counts of 200s and 304s.
async fn poll(
    client: SlamClient,
    path: String,
    hz: f64,
    offset: f64,
    mut stop: watch::Receiver<bool>,
) -> (Tally, u64, u64) {
    let period = Duration::from_secs_f64(1.0 / hz);
    let mut ticker = tokio::time::interval_at(Instant::now() + period.mul_f64(offset), period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (mut tally, mut fresh, mut not_modified) = (Tally::default(), 0, 0);
    let mut etag: Option<String> = None;
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            _ = ticker.tick() => {},
        }
        let t0 = Instant::now();
        let mut rb = client.request(Method::GET, &path);
        if let Some(t) = &etag {
            rb = rb.header(header::IF_NONE_MATCH, t);
        }
        match rb.send().await {
            Ok(res) if res.status() == StatusCode::NOT_MODIFIED => {
                not_modified += 1;
                tally.micros.push(micros(t0.elapsed()));
            }
            Ok(res) if res.status() == StatusCode::OK => {
                etag = res
                    .headers()
                    .get(header::ETAG)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string);
                match res.bytes().await {
                    Ok(_) => {
                        fresh += 1;
                        tally.micros.push(micros(t0.elapsed()));
                    }
                    Err(e) => tally.fail(e),
                }
            }
            Ok(res) => tally.fail(problem(res).await),
            Err(e) => tally.fail(e),
        }
    }
    (tally, fresh, not_modified)
}
