//! The numeric text tables both datasets come as: whitespace-separated columns, `#` comments.

use std::fs;
use std::path::Path;

/// Why a table could not be read; each dataset reader names the file in its own error.
#[derive(Debug)]
pub(crate) enum RowError {
    /// The file could not be read.
    Io(std::io::Error),
    /// A row is malformed.
    Parse {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// Whitespace-separated numeric rows of `path` with at least `cols` columns (`#` comments and
/// blank lines skipped; extra columns ignored), with their 1-based line numbers. Every value
/// must be a finite number.
pub(crate) fn read_rows(path: &Path, cols: usize) -> Result<Vec<(usize, Vec<f64>)>, RowError> {
    let text = fs::read_to_string(path).map_err(RowError::Io)?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |message: String| RowError::Parse {
            line: i + 1,
            message,
        };
        let vals = line
            .split_whitespace()
            .take(cols)
            .map(|s| {
                s.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(format!("not a finite number: {s:?}")))
            })
            .collect::<Result<Vec<f64>, _>>()?;
        if vals.len() < cols {
            return Err(err(format!("expected {cols} columns, got {}", vals.len())));
        }
        rows.push((i + 1, vals));
    }
    Ok(rows)
}

/// Time in whole milliseconds (the files' resolution), for exact merging.
pub(crate) fn ms(t: f64) -> i64 {
    (t * 1000.0).round() as i64
}
