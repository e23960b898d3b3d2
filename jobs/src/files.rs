//! File helpers shared by the jobs that keep data in the repository (held-out sets, the
//! gallery manifest, reports): JSON Lines read and written one record a line, and I/O errors
//! that name the path.

use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::JobError;

/// An I/O error naming the path.
pub(crate) fn io_error(path: &Path, source: std::io::Error) -> JobError {
    JobError::Io { path: path.display().to_string(), source }
}

/// Writes `text` to `path`.
pub(crate) fn write_text(path: &Path, text: &str) -> Result<(), JobError> {
    std::fs::write(path, text).map_err(|e| io_error(path, e))
}

/// Writes `items` as JSON Lines.
pub(crate) fn write_jsonl<T: Serialize>(path: &Path, items: &[T]) -> Result<(), JobError> {
    let mut text = String::new();
    for i in items {
        text.push_str(&serde_json::to_string(i)?);
        text.push('\n');
    }
    write_text(path, &text)
}

/// Reads JSON Lines of `what` records (blank lines skipped); a line that does not parse is
/// an error naming the file and line.
pub(crate) fn read_jsonl<T: DeserializeOwned>(path: &Path, what: &str) -> Result<Vec<T>, JobError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_error(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| {
                JobError::Config(format!("{}:{}: not {what}: {e}", path.display(), n + 1))
            })
        })
        .collect()
}
