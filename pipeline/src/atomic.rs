//! Atomic output files: write to a temporary file in the target's directory, then rename it
//! over the target. A run that fails half-way leaves either the old file or nothing, never a
//! half-written one.

use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::StageError;

/// Writes `path` atomically through `write`. The temporary file is removed on any error.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<(), StageError>
where
    F: FnOnce(&mut BufWriter<&mut std::fs::File>) -> std::io::Result<()>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir)
        .map_err(|e| StageError::file(dir, format!("cannot create directory: {e}")))?;
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(
            ".{}.",
            path.file_name().and_then(|n| n.to_str()).unwrap_or("out")
        ))
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| StageError::file(path, format!("cannot create a temporary file: {e}")))?;
    {
        let mut w = BufWriter::new(tmp.as_file_mut());
        write(&mut w)
            .and_then(|_| w.flush())
            .map_err(|e| StageError::file(path, format!("write failed: {e}")))?;
    }
    tmp.as_file()
        .sync_all()
        .map_err(|e| StageError::file(path, format!("sync failed: {e}")))?;
    tmp.persist(path)
        .map_err(|e| StageError::file(path, format!("cannot rename into place: {}", e.error)))?;
    Ok(())
}

/// Writes bytes atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), StageError> {
    write_atomic(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.txt");
        let r = write_atomic(&p, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("boom"))
        });
        assert!(r.is_err());
        assert!(!p.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "temporary file removed"
        );
        write_bytes_atomic(&p, b"whole").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"whole");
    }
}
