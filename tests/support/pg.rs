//! The PostgreSQL fixture: a schema of its own in the database `SLAMD_TEST_DATABASE_URL`
//! names, dropped at the end. Without the variable or a reachable server a test prints one
//! `SKIPPED` line and returns; with `CI=true` it fails instead.

use std::time::{SystemTime, UNIX_EPOCH};

use slamd::sessions::postgres::target::{connect, Target};

/// A scratch schema; `url` connects to it (its `search_path`).
pub struct PgFixture {
    /// The database URL with this fixture's schema as its search path.
    pub url: String,
    /// The URL the environment gave.
    pub base: String,
    schema: String,
}

fn skip(test: &str, why: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{test}: {why}; CI=true needs PostgreSQL (.ci/run starts it and sets SLAMD_TEST_DATABASE_URL)");
    }
    println!("SKIPPED: {test}: {why} (set SLAMD_TEST_DATABASE_URL)");
}

/// `url` with `schema` as its search path (the `options` startup parameter).
pub fn with_search_path(url: &str, schema: &str) -> String {
    let sep = if url.contains('?') { '&' } else { '?' };
    format!("{url}{sep}options=-c%20search_path%3D{schema}")
}

async fn admin(base: &str) -> Result<tokio_postgres::Client, String> {
    let t = Target::parse(base, None).map_err(|e| e.to_string())?;
    connect(&t, std::time::Duration::from_secs(30))
        .await
        .map_err(|e| e.to_string())
}

impl PgFixture {
    /// A fresh schema for `test`, or `None` (after its SKIPPED line) without a server.
    pub async fn new(test: &str) -> Option<Self> {
        let Ok(base) = std::env::var("SLAMD_TEST_DATABASE_URL") else {
            skip(test, "no PostgreSQL to test against");
            return None;
        };
        let client = match admin(&base).await {
            Ok(c) => c,
            Err(e) => {
                skip(
                    test,
                    &format!("PostgreSQL at SLAMD_TEST_DATABASE_URL is unreachable: {e}"),
                );
                return None;
            }
        };
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let schema = format!("slamd_t_{}_{nanos}", std::process::id());
        client
            .batch_execute(&format!("CREATE SCHEMA {schema}"))
            .await
            .expect("create the test schema");
        Some(Self {
            url: with_search_path(&base, &schema),
            base,
            schema,
        })
    }

    /// A connection to the fixture's schema.
    pub async fn client(&self) -> tokio_postgres::Client {
        admin(&self.url).await.expect("connect")
    }

    /// Runs `sql` in the fixture's schema.
    pub async fn execute(&self, sql: &str) -> u64 {
        let c = admin(&self.url).await.expect("connect");
        c.execute(sql, &[]).await.expect("sql")
    }
}

impl Drop for PgFixture {
    fn drop(&mut self) {
        let (base, schema) = (self.base.clone(), self.schema.clone());
        // A thread of its own: the test's runtime may be the one dropping us.
        let _ = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("runtime");
            rt.block_on(async {
                if let Ok(c) = admin(&base).await {
                    let _ = c
                        .batch_execute(&format!("DROP SCHEMA IF EXISTS {schema} CASCADE"))
                        .await;
                }
            });
        })
        .join();
    }
}
