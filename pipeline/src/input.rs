//! Reading input files without surprises: only regular files are read (a FIFO would block
//! forever, `/dev/zero` never ends, a directory is no file), and never more than a limit,
//! each refusal an error that names the file and says what to do.

use std::io::Read;
use std::path::Path;

use crate::error::StageError;

/// The most bytes read from a text input (encoder log, calibration file) or a capture.
pub const MAX_INPUT_BYTES: u64 = 4 << 30;

/// Checks that `path` is a regular file (following symlinks) and returns its size. `what`
/// names it in the error ("encoder log", "capture").
pub fn check_regular(path: &Path, what: &str) -> Result<u64, StageError> {
    let meta = std::fs::metadata(path)
        .map_err(|e| StageError::file(path, format!("cannot read {what}: {e}")))?;
    if meta.is_file() {
        return Ok(meta.len());
    }
    let kind = file_kind(&meta);
    Err(StageError::file(
        path,
        format!("{what} is {kind}, not a regular file: bedscan reads whole files; save the data to a file first"),
    ))
}

/// "a directory", "a FIFO (named pipe)", ... for messages.
fn file_kind(meta: &std::fs::Metadata) -> &'static str {
    let t = meta.file_type();
    if t.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO (named pipe)";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

/// Reads a whole regular file of at most `limit` bytes.
pub fn read_limited(path: &Path, what: &str, limit: u64) -> Result<Vec<u8>, StageError> {
    let len = check_regular(path, what)?;
    let too_big = |len: u64| {
        StageError::file(
            path,
            format!("{what} has {len} bytes, more than the {limit} bedscan reads"),
        )
    };
    if len > limit {
        return Err(too_big(len));
    }
    let file = std::fs::File::open(path)
        .map_err(|e| StageError::file(path, format!("cannot read {what}: {e}")))?;
    // The file may grow while it is read: never past the limit.
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| StageError::file(path, format!("cannot read {what}: {e}")))?;
    if bytes.len() as u64 > limit {
        return Err(too_big(bytes.len() as u64));
    }
    Ok(bytes)
}

/// Reads a whole regular UTF-8 text file (at most [`MAX_INPUT_BYTES`]).
pub fn read_to_string(path: &Path, what: &str) -> Result<String, StageError> {
    let bytes = read_limited(path, what, MAX_INPUT_BYTES)?;
    String::from_utf8(bytes).map_err(|e| {
        StageError::file(
            path,
            format!(
                "{what} is not UTF-8 text (byte offset {})",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_regular_files_are_refused_with_their_kind() {
        let dir = tempfile::tempdir().unwrap();
        let e = read_to_string(dir.path(), "encoder log")
            .unwrap_err()
            .to_string();
        assert!(e.contains("is a directory"), "{e}");
        #[cfg(unix)]
        {
            let e = read_to_string(Path::new("/dev/zero"), "capture")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("character device") && e.contains("/dev/zero"),
                "{e}"
            );
            let fifo = dir.path().join("fifo");
            let made = std::process::Command::new("mkfifo").arg(&fifo).status();
            if made.is_ok_and(|s| s.success()) {
                // Returns at once: a FIFO is never opened (that would block without a writer).
                let e = read_to_string(&fifo, "capture").unwrap_err().to_string();
                assert!(e.contains("FIFO"), "{e}");
            } else {
                eprintln!("SKIPPED the FIFO case: mkfifo is not available");
            }
        }
    }

    #[test]
    fn the_limit_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big.csv");
        std::fs::write(&p, vec![b'x'; 100]).unwrap();
        let e = read_limited(&p, "encoder log", 99).unwrap_err().to_string();
        assert!(e.contains("100 bytes, more than the 99"), "{e}");
        assert_eq!(read_limited(&p, "encoder log", 100).unwrap().len(), 100);
        std::fs::write(&p, [0xff, 0xfe]).unwrap();
        assert!(read_to_string(&p, "log")
            .unwrap_err()
            .to_string()
            .contains("not UTF-8"));
    }
}
