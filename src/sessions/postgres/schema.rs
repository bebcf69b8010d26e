//! The tables of the PostgreSQL store, created (or checked) at open under an advisory lock,
//! so that nodes starting together do not race.

use tokio_postgres::Client;

/// The schema this build writes and reads (`slamd_meta.schema_version`).
pub const SCHEMA_VERSION: i64 = 1;

/// Serialises the creation of the tables between nodes (any constant of our own).
const SCHEMA_LOCK: i64 = 0x5_1a3d;

/// The tables. Ids are the 16 bytes of the session's UUID; times are the database's clock.
const TABLES: &str = "
CREATE TABLE IF NOT EXISTS slamd_meta (key text PRIMARY KEY, value bigint NOT NULL);
CREATE TABLE IF NOT EXISTS slamd_cluster (
    id integer PRIMARY KEY CHECK (id = 1),
    forwarding_key text NOT NULL);
CREATE TABLE IF NOT EXISTS slamd_nodes (
    id text PRIMARY KEY,
    advertise text,
    heartbeat timestamptz NOT NULL);
CREATE TABLE IF NOT EXISTS slamd_leases (
    session bytea PRIMARY KEY,
    node text NOT NULL,
    epoch bigint NOT NULL,
    expires_at timestamptz NOT NULL);
CREATE TABLE IF NOT EXISTS slamd_sessions (
    id bytea PRIMARY KEY,
    created_at double precision NOT NULL,
    spec bytea NOT NULL,
    crc bigint NOT NULL,
    owner text);
CREATE INDEX IF NOT EXISTS slamd_sessions_owner ON slamd_sessions (owner);
CREATE TABLE IF NOT EXISTS slamd_batches (
    session bytea NOT NULL REFERENCES slamd_sessions (id) ON DELETE CASCADE,
    n bigint NOT NULL,
    body bytea NOT NULL,
    crc bigint NOT NULL,
    PRIMARY KEY (session, n));
CREATE TABLE IF NOT EXISTS slamd_checkpoints (
    session bytea NOT NULL REFERENCES slamd_sessions (id) ON DELETE CASCADE,
    upto bigint NOT NULL,
    part integer NOT NULL,
    parts integer NOT NULL,
    body bytea NOT NULL,
    crc bigint NOT NULL,
    PRIMARY KEY (session, upto, part));
CREATE TABLE IF NOT EXISTS slamd_trajectory (
    session bytea NOT NULL REFERENCES slamd_sessions (id) ON DELETE CASCADE,
    first bigint NOT NULL,
    last bigint NOT NULL,
    body bytea NOT NULL,
    crc bigint NOT NULL,
    PRIMARY KEY (session, first));
";

/// Why the schema cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    /// The database said no.
    #[error("{0}")]
    Database(#[from] tokio_postgres::Error),
    /// Another schema version.
    #[error(
        "the database holds slamd store schema {found}; this build reads {SCHEMA_VERSION} only"
    )]
    Other {
        /// What it holds.
        found: i64,
    },
}

/// Creates the tables if missing and checks the schema version; returns the cluster's
/// forwarding key (made by the first node that starts: see [`crate::cluster`]).
pub async fn migrate(client: &mut Client) -> Result<String, SchemaError> {
    let tx = client.transaction().await?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&SCHEMA_LOCK])
        .await?;
    tx.batch_execute(TABLES).await?;
    let found: Option<i64> = tx
        .query_opt(
            "SELECT value FROM slamd_meta WHERE key = 'schema_version'",
            &[],
        )
        .await?
        .map(|r| r.get(0));
    match found {
        None => {
            tx.execute(
                "INSERT INTO slamd_meta (key, value) VALUES ('schema_version', $1)",
                &[&SCHEMA_VERSION],
            )
            .await?;
        }
        Some(v) if v == SCHEMA_VERSION => {}
        Some(found) => return Err(SchemaError::Other { found }),
    }
    tx.execute(
        "INSERT INTO slamd_cluster (id, forwarding_key) VALUES (1, $1) ON CONFLICT (id) DO NOTHING",
        &[&new_key()],
    )
    .await?;
    let key: String = tx
        .query_one("SELECT forwarding_key FROM slamd_cluster WHERE id = 1", &[])
        .await?
        .get(0);
    tx.commit().await?;
    Ok(key)
}

/// 32 bytes of the OS's random source, in hex.
fn new_key() -> String {
    use rand::RngCore;
    let mut b = [0u8; 32];
    rand::rngs::OsRng.fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}
