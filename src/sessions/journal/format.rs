//! The on-disk format: framing a record, reading segments back ([`scan`]), creating
//! segments and writing a new journal.

use super::*;

pub(super) fn segment_name(first: u64) -> String {
    format!("{first:020}.log")
}

pub(super) fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

pub(super) fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// Appends record `seq` to `out`.
pub(super) fn frame(out: &mut Vec<u8>, seq: u64, id: &SessionId, n: u64, body: &[u8]) {
    let start = out.len();
    out.extend_from_slice(&(body.len() as u32).to_le_bytes());
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(id.as_bytes());
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&body_crc(id, n, body).to_le_bytes());
    let head = crc(&[&out[start..start + 40]]);
    out.extend_from_slice(&head.to_le_bytes());
    out.extend_from_slice(body);
}

/// The record whose header starts at `at`, if its header checks and its body fits in `b`.
pub(super) fn record_at(b: &[u8], at: usize) -> Option<Record> {
    let head = b.get(at..at + HEAD)?;
    if crc(&[&head[..40]]) != u32_at(head, 40) {
        return None;
    }
    let len = u32_at(head, 0);
    if len > MAX_BODY {
        return None;
    }
    let body = b.get(at + HEAD..at + HEAD + len as usize)?;
    Some(Record {
        seq: u64_at(head, 4),
        session: SessionId::from_slice(&head[12..28]).ok()?,
        n: u64_at(head, 28),
        body: body.to_vec(),
        body_crc: u32_at(head, 36),
        at: (0, at as u64),
    })
}

pub(super) fn file_head(journal: u64) -> [u8; FILE_HEAD] {
    let mut h = [0u8; FILE_HEAD];
    h[..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[16..24].copy_from_slice(&journal.to_le_bytes());
    h
}

/// Reads every segment in `dir` (a journal directory), oldest first. Changes nothing.
pub fn scan(dir: &Path) -> io::Result<Scan> {
    let names = segment_files(dir)?;
    let mut out = Scan::default();
    let last_index = names.len().saturating_sub(1);
    for (i, (first, path)) in names.into_iter().enumerate() {
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            // Deleted (truncation) since the listing: it held nothing anyone needs.
            Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
            Err(e) => return Err(e),
        };
        out.read_segment(first, path, &bytes, i == last_index);
    }
    Ok(out)
}

/// The segment files in `dir` (`<first seq>.log`), in order of their first record.
fn segment_files(dir: &Path) -> io::Result<Vec<(u64, PathBuf)>> {
    let mut names: Vec<(u64, PathBuf)> = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(names),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let path = entry?.path();
        let first = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".log"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(first) = first {
            names.push((first, path));
        }
    }
    names.sort();
    Ok(names)
}

impl Scan {
    /// Reads one segment's records after those already read, reporting what is damaged.
    /// `last`: the newest segment, the one a crash may have left short.
    fn read_segment(&mut self, first: u64, path: PathBuf, bytes: &[u8], last: bool) {
        if !self.header_readable(first, &path, bytes, last) {
            return;
        }
        let valid_len = self.read_records(first, &path, bytes, last);
        self.segments.push(Segment {
            first,
            path,
            valid_len: valid_len as u64,
            file_len: bytes.len() as u64,
        });
    }

    /// Whether a segment's header is slamd's and this journal's; a segment whose header never
    /// reached the disk is kept empty when it is the newest (the crash came while it was
    /// being created) and reported otherwise.
    fn header_readable(&mut self, first: u64, path: &Path, bytes: &[u8], last: bool) -> bool {
        let name = path.display();
        let empty = |out: &mut Scan| {
            out.segments.push(Segment {
                first,
                path: path.to_path_buf(),
                valid_len: 0,
                file_len: bytes.len() as u64,
            })
        };
        if bytes.len() < FILE_HEAD {
            if last {
                // Created, its header not yet written, when the process died.
                empty(self);
            } else {
                self.damage
                    .push(format!("{name}: too short for a segment header"));
                if bytes.iter().any(|b| *b != 0) {
                    self.unreadable.push(path.to_path_buf());
                }
            }
            return false;
        }
        if &bytes[..8] != MAGIC || u32_at(bytes, 8) != VERSION {
            // After a power loss a segment's size may have reached the disk and its bytes not
            // (`os` durability syncs a segment only once it is closed): a file of zeros held
            // nothing that can be read, and the sessions whose records are missing say so.
            let zeros = bytes.iter().all(|b| *b == 0);
            if zeros && last {
                empty(self);
            } else if zeros {
                self.damage.push(format!(
                    "{name}: only zeros (its bytes never reached the disk)"
                ));
            } else {
                self.damage.push(format!(
                    "{name}: not a slamd journal segment (format {VERSION})"
                ));
                self.unreadable.push(path.to_path_buf());
            }
            return false;
        }
        let id = u64_at(bytes, 16);
        match self.id {
            Some(j) if j != id => {
                self.damage
                    .push(format!("{name}: belongs to another journal; not read"));
                self.unreadable.push(path.to_path_buf());
                false
            }
            _ => {
                self.id = Some(id);
                true
            }
        }
    }

    /// Reads a segment's records (its header checked), resynchronising after damage; returns
    /// the length of its readable prefix.
    fn read_records(&mut self, first: u64, path: &Path, bytes: &[u8], last: bool) -> usize {
        let name = path.display();
        let mut at = FILE_HEAD;
        let mut prev = self.records.last().map(|r| r.seq);
        let mut valid_len = at;
        while at < bytes.len() {
            let next = record_at(bytes, at).filter(|r| prev.is_none_or(|p| r.seq > p));
            let Some(r) = next else {
                // Lost framing: look for the next record that checks.
                let found = (at + 1..bytes.len().saturating_sub(HEAD - 1)).find_map(|q| {
                    record_at(bytes, q)
                        .filter(|r| prev.is_none_or(|p| r.seq > p))
                        .map(|r| (q, r))
                });
                let Some((q, r)) = found else {
                    if !last {
                        self.damage.push(format!(
                            "{name}: its last {} bytes are unreadable",
                            bytes.len() - at
                        ));
                    }
                    break;
                };
                self.damage.push(format!(
                    "{name}: bytes {at}..{q} are unreadable (records {} to {} lost)",
                    prev.map_or(first, |p| p + 1),
                    r.seq - 1
                ));
                // Reported: not again as a gap.
                prev = Some(r.seq - 1);
                at = q;
                continue;
            };
            if let Some(p) = prev {
                if r.seq != p + 1 {
                    self.damage.push(format!(
                        "{name}: records {} to {} are missing",
                        p + 1,
                        r.seq - 1
                    ));
                }
            }
            at += HEAD + r.body.len();
            valid_len = at;
            prev = Some(r.seq);
            self.records.push(Record {
                at: (self.segments.len(), r.at.1),
                ..r
            });
        }
        valid_len
    }
}

pub(super) fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Creates segment `first` with its header.
pub(super) fn create_segment(
    dir: &Path,
    journal: u64,
    first: u64,
    fsync: bool,
) -> io::Result<File> {
    let path = dir.join(segment_name(first));
    let file = File::options()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(&path)?;
    file.write_all_at(&file_head(journal), 0)?;
    if fsync {
        file.sync_data()?;
        sync_dir(dir)?;
    }
    Ok(file)
}

/// Writes `records` (in sequence order, from an older schema's log table) as a new journal
/// `journal` in `dir`, synced. Whatever `dir` held is removed first.
pub(crate) fn write_new(
    dir: &Path,
    journal: u64,
    records: impl IntoIterator<Item = (u64, SessionId, u64, Vec<u8>)>,
) -> io::Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir)?;
    }
    std::fs::create_dir_all(dir)?;
    let mut records = records.into_iter().peekable();
    let first = records.peek().map_or(1, |r| r.0);
    let file = create_segment(dir, journal, first, false)?;
    let mut buf = Vec::new();
    for (seq, id, n, body) in records {
        frame(&mut buf, seq, &id, n, &body);
    }
    file.write_all_at(&buf, FILE_HEAD as u64)?;
    file.sync_all()?;
    if let Some(parent) = dir.parent() {
        sync_dir(parent)?;
    }
    sync_dir(dir)
}
