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
    StagedFile::write(path, |mut file| {
        let mut w = BufWriter::new(&mut file);
        write(&mut w)
            .and_then(|_| w.flush())
            .map_err(|e| e.to_string())
    })?
    .commit()
}

/// A complete file written next to its target under a temporary name, not yet visible. The
/// executor stages every dump this way and commits them only when the whole run succeeded, so
/// a failed run leaves no output file at all. Dropping it removes the temporary file.
#[derive(Debug)]
pub struct StagedFile {
    tmp: tempfile::NamedTempFile,
    target: std::path::PathBuf,
}

impl StagedFile {
    /// Writes the whole file through `write` (given its own handle of the temporary file,
    /// for writers that need `Write + Seek + 'static`, like the LAS writer).
    pub fn write<F>(path: &Path, write: F) -> Result<StagedFile, StageError>
    where
        F: FnOnce(std::fs::File) -> Result<(), String>,
    {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::create_dir_all(dir)
            .map_err(|e| StageError::file(dir, format!("cannot create directory: {e}")))?;
        let tmp = tempfile::Builder::new()
            .prefix(&format!(
                ".{}.",
                path.file_name().and_then(|n| n.to_str()).unwrap_or("out")
            ))
            .suffix(".tmp")
            .tempfile_in(dir)
            .map_err(|e| StageError::file(path, format!("cannot create a temporary file: {e}")))?;
        let handle = tmp
            .as_file()
            .try_clone()
            .map_err(|e| StageError::file(path, format!("cannot open the temporary file: {e}")))?;
        write(handle).map_err(|e| StageError::file(path, format!("write failed: {e}")))?;
        tmp.as_file()
            .sync_all()
            .map_err(|e| StageError::file(path, format!("sync failed: {e}")))?;
        Ok(StagedFile {
            tmp,
            target: path.to_path_buf(),
        })
    }

    /// The file's final path.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Size of the written file in bytes.
    pub fn len(&self) -> u64 {
        self.tmp.as_file().metadata().map(|m| m.len()).unwrap_or(0)
    }

    /// True for an empty file.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Renames the file into place.
    pub fn commit(self) -> Result<(), StageError> {
        let target = self.target;
        self.tmp.persist(&target).map_err(|e| {
            StageError::file(&target, format!("cannot rename into place: {}", e.error))
        })?;
        Ok(())
    }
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
        let staged = StagedFile::write(&dir.path().join("staged.txt"), |mut f| {
            f.write_all(b"abc").map_err(|e| e.to_string())
        })
        .unwrap();
        assert_eq!(staged.len(), 3);
        assert!(
            !dir.path().join("staged.txt").exists(),
            "invisible until committed"
        );
        staged.commit().unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("staged.txt")).unwrap(),
            b"abc"
        );
        let dropped = StagedFile::write(&dir.path().join("dropped.txt"), |_| Ok(())).unwrap();
        drop(dropped);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            2,
            "dropped file removed"
        );
        assert_eq!(std::fs::read(&p).unwrap(), b"whole");
    }
}
