//! Opening a data directory: the lock, the schema (refusing another one), the journal and
//! the threads.

use super::*;

/// Why a database of another schema is not opened, and for an older one how its sessions are
/// carried forward.
pub(super) fn other_schema(found: i64) -> String {
    if found > SCHEMA {
        return format!(
            "store schema {found} was written by a newer slamd; this one reads schema {SCHEMA}"
        );
    }
    format!(
        "store schema {found} was written by an older slamd; this one reads schema {SCHEMA} \
         only. To carry the sessions forward, start the slamd that wrote this directory, export \
         each session (GET /v1/sessions/{{id}}/export) and import the documents into a server \
         on a new data directory (POST /v1/sessions/import)"
    )
}

impl Store {
    /// Opens (creating if needed) the database in `config.dir` and locks it for this process.
    pub fn open(config: &StoreConfig) -> Result<Self, StoreError> {
        let path = config.dir.join(DB_FILE);
        std::fs::create_dir_all(&config.dir).map_err(|e| open_error(&config.dir, e))?;
        // A lock the OS drops when this process exits, even by SIGKILL: one server per
        // directory. (SQLite's exclusive locking mode would do it too, but then only one
        // connection could use the database, and checkpoints would stall commits.)
        let lock_path = config.dir.join(LOCK_FILE);
        let lock = std::fs::File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| open_error(&lock_path, e))?;
        lock.try_lock().map_err(|e| match e {
            std::fs::TryLockError::WouldBlock => open_error(
                &path,
                "the database is locked: another slamd is using this data directory",
            ),
            std::fs::TryLockError::Error(e) => open_error(&lock_path, e),
        })?;
        let conn = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        let sync = match config.durability {
            Durability::Fsync => "FULL",
            Durability::Os => "NORMAL",
        };
        conn.execute_batch(&format!(
            "PRAGMA journal_mode = WAL;
             PRAGMA synchronous = {sync};
             PRAGMA foreign_keys = ON;
             PRAGMA journal_size_limit = 67108864;
             PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT};
             PRAGMA cache_size = -65536;"
        ))
        .map_err(|e| open_error(&path, in_use(e)))?;
        let meta = |key: &str| -> Option<i64> {
            conn.query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
                .ok()
        };
        let found_schema = meta("schema");
        if let Some(found) = found_schema.filter(|v| *v != SCHEMA) {
            return Err(open_error(&path, other_schema(found)));
        }
        let tracked = found_schema.is_some() && meta("acks").is_some();
        Self::schema(&conn).map_err(|e| open_error(&path, in_use(e)))?;
        let journal_dir = config.dir.join(journal::JOURNAL_DIR);
        let journal_id = Self::journal_id(&conn, &journal_dir).map_err(|e| open_error(&path, e))?;
        let acks_found = match acks::read(&journal_dir, journal_id) {
            Err(e) => {
                return Err(open_error(
                    &path,
                    format!(
                        "{e}: restore it, or empty it (`: > {}`) to start without checking \
                         how far each session was acknowledged",
                        journal_dir.join(acks::ACKS_FILE).display()
                    ),
                ))
            }
            Ok(acks::Found::Missing) if tracked => {
                return Err(open_error(
                    &path,
                    format!(
                        "{} is missing: it records how far each session was acknowledged \
                         (restore it, or create it empty to start without that check)",
                        journal_dir.join(acks::ACKS_FILE).display()
                    ),
                ))
            }
            Ok(acks::Found::Missing) => AcksAtOpen::Untracked { reset: false },
            Ok(acks::Found::Reset) => AcksAtOpen::Untracked { reset: true },
            Ok(acks::Found::Marks { acks, damaged }) => AcksAtOpen::Marks { acks, damaged },
        };
        let seed = Self::seed(&conn).map_err(|e| open_error(&path, e))?;
        let counters = Arc::new(StoreCounters::default());
        let fsync = config.durability == Durability::Fsync;
        let opened = Journal::open(
            &journal_dir,
            journal_id,
            fsync,
            config.log_span.max(1),
            &seed,
            counters.clone(),
        )
        .map_err(|e| open_error(&journal_dir, e))?;
        for r in &opened.repaired {
            tracing::warn!(repaired = %r, "the journal's torn tail was cut off");
        }
        for d in &opened.damage {
            tracing::error!(damage = %d, "the journal is damaged; the sessions it held report what they miss");
        }
        let journal = Arc::new(opened.journal);
        // With `os` durability it syncs only the acknowledgement ledger.
        let syncer = {
            let journal = journal.clone();
            Some(
                std::thread::Builder::new()
                    .name("slamd-sync".into())
                    .spawn(move || journal.sync_loop())
                    .map_err(|e| open_error(&path, e))?,
            )
        };
        let side = Connection::open(&path).map_err(|e| open_error(&path, e))?;
        side.execute_batch(&format!(
            "PRAGMA synchronous = {sync}; PRAGMA busy_timeout = 1000;"
        ))
        .map_err(|e| open_error(&path, e))?;
        let (chores, chores_rx) = mpsc::channel();
        let housekeeper = std::thread::Builder::new()
            .name("slamd-housekeeping".into())
            .spawn({
                let (counters, journal) = (counters.clone(), journal.clone());
                move || housekeeping(&chores_rx, &side, &journal, fsync, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        if journal.can_cut() {
            // Records nobody needs since before the start (sessions deleted, say).
            let _ = chores.send(Chore::Cut);
        }
        let conn = Arc::new(Mutex::new(Some(Db {
            conn,
            journal: journal.clone(),
            chores: Some(chores),
            checkpointed_at: 0,
            chunk: CHECKPOINT_CHUNK,
        })));
        let (tx, rx) = mpsc::channel();
        let writer = std::thread::Builder::new()
            .name("slamd-store".into())
            .spawn({
                let (conn, counters) = (conn.clone(), counters.clone());
                move || write_loop(&rx, &conn, &counters)
            })
            .map_err(|e| open_error(&path, e))?;
        Ok(Self {
            journal,
            recovered: Mutex::new(Some(opened.records)),
            syncer: Mutex::new(syncer),
            conn,
            queue: Mutex::new(Some(tx)),
            writer: Mutex::new(Some(writer)),
            snapshot_every: config.snapshot_every.max(1),
            log_span: config.log_span.max(1),
            path,
            counters,
            housekeeper: Mutex::new(Some(housekeeper)),
            lock: Mutex::new(Some(lock)),
            acks_found: Mutex::new(Some(acks_found)),
            journal_id,
            journal_dir,
            fsync,
        })
    }

    /// The journal's id; for a new database, a new empty journal's.
    fn journal_id(conn: &Connection, dir: &Path) -> Result<u64, String> {
        let e = |e: rusqlite::Error| e.to_string();
        let found: Option<i64> = conn
            .query_row("SELECT value FROM meta WHERE key = 'journal'", [], |r| {
                r.get(0)
            })
            .optional()
            .map_err(e)?;
        match found {
            Some(_) if !dir.is_dir() => {
                return Err(format!(
                    "{} is missing: it holds every session's log (restore it, or move \
                     {DB_FILE} away to start empty)",
                    dir.display()
                ))
            }
            Some(id) => return Ok(id as u64),
            None => {}
        }
        // A database without a journal over a journal that holds something: the database
        // lost what it had (its WAL deleted before it reached the main file, or the file
        // replaced). Making a new journal would delete every session's log.
        let held = journal::scan(dir)
            .map(|s| !s.records.is_empty() || !s.damage.is_empty())
            .unwrap_or(true)
            || acks::exists(dir);
        if held {
            return Err(format!(
                "{DB_FILE} has no journal, but {} holds one: the database lost its \
                 transactions ({DB_FILE}-wal deleted or damaged, or {DB_FILE} replaced?). \
                 Restore them, or move {} away too to start empty",
                dir.display(),
                dir.display()
            ));
        }
        let id = uuid::Uuid::new_v4().as_u64_pair().0;
        journal::write_new(dir, id, std::iter::empty())
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        conn.execute(
            "INSERT INTO meta (key, value) VALUES ('journal', ?1)",
            [id as i64],
        )
        .map_err(e)?;
        Ok(id)
    }

    /// Creates the tables of a new database (its journal still to make), in one transaction.
    fn schema(conn: &Connection) -> rusqlite::Result<()> {
        conn.execute_batch(&format!(
            "BEGIN EXCLUSIVE;
             CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
             INSERT OR IGNORE INTO meta (key, value) VALUES ('schema', {SCHEMA});
             CREATE TABLE IF NOT EXISTS sessions (
                 id BLOB PRIMARY KEY,
                 created_at REAL NOT NULL,
                 spec BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 owner TEXT);
             CREATE TABLE IF NOT EXISTS checkpoints {CHECKPOINTS};
             CREATE TABLE IF NOT EXISTS trajectory (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 first INTEGER NOT NULL,
                 last INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL,
                 PRIMARY KEY (session, first));
             CREATE TABLE IF NOT EXISTS failed_log (
                 session BLOB NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
                 n INTEGER NOT NULL,
                 body BLOB NOT NULL,
                 crc INTEGER NOT NULL);
             COMMIT;"
        ))
    }

    /// What the database knows of the sessions, for the journal's bookkeeping: every session
    /// and the two newest checkpoints of each, older first.
    fn seed(conn: &Connection) -> rusqlite::Result<Seed> {
        let mut seed = Seed::default();
        let mut q = conn.prepare(
            "SELECT session, upto FROM checkpoints WHERE part = 0
             ORDER BY session, upto DESC, copy DESC",
        )?;
        let mut rows = q.query([])?;
        let mut newest: HashMap<SessionId, Vec<u64>> = HashMap::new();
        while let Some(r) = rows.next()? {
            let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) else {
                continue;
            };
            let kept = newest.entry(id).or_default();
            if kept.len() < 2 {
                kept.insert(0, r.get::<_, i64>(1)? as u64);
            }
        }
        for (id, uptos) in newest {
            seed.checkpoints.extend(uptos.into_iter().map(|u| (id, u)));
        }
        let mut q = conn.prepare("SELECT id FROM sessions")?;
        let mut rows = q.query([])?;
        while let Some(r) = rows.next()? {
            if let Ok(id) = SessionId::from_slice(&r.get::<_, Vec<u8>>(0)?) {
                seed.sessions.push(id);
            }
        }
        Ok(seed)
    }
}
