//! Output files, written so that nothing half-done is ever seen or left behind.
//!
//! - Every file is first written completely (and synced) to a hidden temporary file next to
//!   its target ([`StagedFile`]), then renamed over the target. A run's files are collected
//!   in one [`StagedOutputs`] and renamed together at its end, or not at all: if one rename
//!   fails, the ones already done are rolled back (the old files are kept as hard links until
//!   the whole set is in place).
//! - A temporary file's name carries the process that made it:
//!   `.NAME.bedscan-PID-START.RANDOM.tmp` (START is the process's start time, so a reused pid
//!   is told apart). The first time a process stages a file in a directory it removes the
//!   temporary files there whose process is provably dead (killed by SIGKILL, power cut).
//! - [`remove_own_temp_files`] removes this process's temporary files, and stops new ones
//!   from being made; the command line calls it on SIGINT/SIGTERM/SIGHUP and when stdout is
//!   closed, just before it exits.
//! - [`check_output_path`] tells before any work starts whether a file could be written at a
//!   path (its directory is no file, it can be created and written, the target is no
//!   directory), so a run that cannot store its results fails at once.

use std::collections::BTreeSet;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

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

/// Writes bytes atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), StageError> {
    write_atomic(path, |w| w.write_all(bytes))
}

/// The directories this process staged files in, and whether it is stopping. Creating a
/// temporary file, committing files and [`remove_own_temp_files`] hold this lock, so a
/// signal's clean-up never races with a file being created or renamed.
struct TempRegistry {
    dirs: BTreeSet<PathBuf>,
    stopping: bool,
}

static REGISTRY: Mutex<TempRegistry> = Mutex::new(TempRegistry {
    dirs: BTreeSet::new(),
    stopping: false,
});

fn registry() -> MutexGuard<'static, TempRegistry> {
    REGISTRY.lock().unwrap_or_else(|p| p.into_inner())
}

/// `bedscan-PID-START`: this process, in every temporary file name it makes.
fn process_tag() -> &'static str {
    static TAG: OnceLock<String> = OnceLock::new();
    TAG.get_or_init(|| {
        let pid = std::process::id();
        format!("bedscan-{pid}-{}", process_start(pid).unwrap_or(0))
    })
}

/// A process's start time (clock ticks since boot, /proc/PID/stat field 22), where the
/// system tells it (Linux). `None` when there is no such process.
fn process_start(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces and parentheses: count after the last ')'.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(19)?.parse().ok()
}

/// The (pid, start) of a temporary file bedscan made, from its name.
fn temp_owner(name: &str) -> Option<(u32, u64)> {
    if !name.starts_with('.') || !name.ends_with(".tmp") {
        return None;
    }
    let tag = &name[name.rfind(".bedscan-")? + ".bedscan-".len()..];
    let tag = &tag[..tag.find('.')?];
    let (pid, start) = tag.split_once('-')?;
    Some((pid.parse().ok()?, start.parse().ok()?))
}

/// True when the process that made a temporary file is certainly gone: no process has its
/// pid, or the one that has it started at another time. Without /proc nothing is certain.
fn owner_is_dead(pid: u32, start: u64) -> bool {
    if !Path::new("/proc/self/stat").exists() || start == 0 {
        return false;
    }
    match process_start(pid) {
        None => !Path::new(&format!("/proc/{pid}")).exists(),
        Some(now) => now != start,
    }
}

/// Removes the temporary files of dead bedscan processes in `dir`; returns how many.
pub fn remove_stale_temp_files(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some((pid, start)) = name.to_str().and_then(temp_owner) else {
            continue;
        };
        let is_file = entry.file_type().is_ok_and(|t| t.is_file());
        if is_file && owner_is_dead(pid, start) && std::fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Removes every temporary file this process has made (staged, not yet committed) and
/// refuses to make new ones from now on: call it just before the process exits on a signal
/// or a closed stdout. Returns how many files it removed.
pub fn remove_own_temp_files() -> usize {
    let mut reg = registry();
    reg.stopping = true;
    let tag = format!(".{}.", process_tag());
    let mut removed = 0;
    for dir in &reg.dirs {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let ours = name
                .to_str()
                .is_some_and(|n| n.contains(&tag) && temp_owner(n).is_some());
            if ours && std::fs::remove_file(entry.path()).is_ok() {
                removed += 1;
            }
        }
    }
    // Keep the lock: a worker thread must not create a file between this and the exit.
    std::mem::forget(reg);
    removed
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// A temporary file next to `path`, named for this process.
fn create_temp(path: &Path) -> Result<tempfile::NamedTempFile, StageError> {
    let dir = parent_dir(path);
    std::fs::create_dir_all(dir)
        .map_err(|e| StageError::file(dir, format!("cannot create directory: {e}")))?;
    let mut reg = registry();
    if reg.stopping {
        return Err(StageError::file(path, "not written: bedscan is stopping"));
    }
    if reg.dirs.insert(dir.to_path_buf()) {
        remove_stale_temp_files(dir);
    }
    tempfile::Builder::new()
        .prefix(&format!(
            ".{}.{}.",
            path.file_name().and_then(|n| n.to_str()).unwrap_or("out"),
            process_tag()
        ))
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| StageError::file(path, format!("cannot create a temporary file: {e}")))
}

/// A complete file written next to its target under a temporary name, not yet visible.
/// Dropping it removes the temporary file.
#[derive(Debug)]
pub struct StagedFile {
    tmp: tempfile::NamedTempFile,
    target: PathBuf,
}

impl StagedFile {
    /// Writes the whole file through `write` (given its own handle of the temporary file,
    /// for writers that need `Write + Seek + 'static`, like the LAS writer). The closure
    /// must flush what it buffers; the file is synced to disk here, so a full disk or a
    /// failing device is an error naming `path`, never a later surprise.
    pub fn write<F>(path: &Path, write: F) -> Result<StagedFile, StageError>
    where
        F: FnOnce(std::fs::File) -> Result<(), String>,
    {
        let tmp = create_temp(path)?;
        let handle = tmp
            .as_file()
            .try_clone()
            .map_err(|e| StageError::file(path, format!("cannot open the temporary file: {e}")))?;
        write(handle).map_err(|e| StageError::file(path, format!("write failed: {e}")))?;
        tmp.as_file()
            .sync_all()
            .map_err(|e| StageError::file(path, format!("write failed (sync): {e}")))?;
        Ok(StagedFile {
            tmp,
            target: path.to_path_buf(),
        })
    }

    /// An empty staged file, written bit by bit through [`StagedFile::file`] (a recording
    /// that takes minutes): it has this process's temporary name, so a signal's clean-up or
    /// a later run removes it like any other. Sync it before [`StagedFile::commit`].
    pub fn create(path: &Path) -> Result<StagedFile, StageError> {
        Ok(StagedFile {
            tmp: create_temp(path)?,
            target: path.to_path_buf(),
        })
    }

    /// The temporary file, for writing.
    pub fn file(&self) -> &std::fs::File {
        self.tmp.as_file()
    }

    /// Writes `bytes` as the whole file.
    pub fn bytes(path: &Path, bytes: &[u8]) -> Result<StagedFile, StageError> {
        Self::write(path, |mut file| {
            file.write_all(bytes).map_err(|e| e.to_string())
        })
    }

    /// The file's final path.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Where the content is until it is committed.
    pub fn temp_path(&self) -> &Path {
        self.tmp.path()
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
        commit_all(vec![self]).map(|_| ())
    }

    fn rename_into_place(self) -> Result<(), StageError> {
        let target = self.target;
        // Temporary files are created 0600; an output file gets the usual 0644.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = self
                .tmp
                .as_file()
                .set_permissions(std::fs::Permissions::from_mode(0o644));
        }
        self.tmp.persist(&target).map_err(|e| {
            StageError::file(&target, format!("cannot rename into place: {}", e.error))
        })?;
        Ok(())
    }
}

/// Renames every file into place, or none: on a failure the files already renamed are put
/// back as they were (the previous file restored, or a new one removed). Returns the paths.
pub fn commit_all(files: Vec<StagedFile>) -> Result<Vec<PathBuf>, StageError> {
    static BACKUPS: AtomicU64 = AtomicU64::new(0);
    let reg = registry();
    if reg.stopping {
        return Err(StageError::failed(
            "outputs not committed: bedscan is stopping",
        ));
    }
    // (target, the hard link holding the file it replaced)
    let mut done: Vec<(PathBuf, Option<PathBuf>)> = vec![];
    let mut failure = None;
    for file in files {
        let target = file.target.clone();
        let backup = target.is_file().then(|| {
            let n = BACKUPS.fetch_add(1, Ordering::Relaxed);
            let name = target.file_name().and_then(|n| n.to_str()).unwrap_or("out");
            parent_dir(&target).join(format!(".{name}.{}.old{n}.tmp", process_tag()))
        });
        // Without hard links (some file systems) the old file cannot be kept: no rollback.
        let backup = backup.filter(|b| std::fs::hard_link(&target, b).is_ok());
        match file.rename_into_place() {
            Ok(()) => done.push((target, backup)),
            Err(e) => {
                if let Some(b) = backup {
                    let _ = std::fs::remove_file(b);
                }
                failure = Some(e);
                break;
            }
        }
    }
    if let Some(e) = failure {
        for (target, backup) in done.into_iter().rev() {
            let _ = match backup {
                Some(b) => std::fs::rename(b, &target),
                None => std::fs::remove_file(&target),
            };
        }
        return Err(e);
    }
    drop(reg);
    Ok(done
        .into_iter()
        .map(|(target, backup)| {
            if let Some(b) = backup {
                let _ = std::fs::remove_file(b);
            }
            target
        })
        .collect())
}

/// Where a run's files go until its end. Stages write through [`RunContext::outputs`]
/// (crate::RunContext): inside a run the engine commits their files with the dumps and
/// report.json, all together or none; outside one (a stage called directly, in tests) a
/// file is committed as soon as it is written.
#[derive(Clone, Debug, Default)]
pub struct StagedOutputs {
    /// `None`: commit at once.
    pending: Option<Arc<Mutex<Vec<StagedFile>>>>,
}

impl StagedOutputs {
    /// A set committed by [`StagedOutputs::commit`].
    pub fn transaction() -> Self {
        StagedOutputs {
            pending: Some(Arc::default()),
        }
    }

    /// Adds a written file. Two files of one run for the same path are an error.
    pub fn add(&self, file: StagedFile) -> Result<(), StageError> {
        let Some(pending) = &self.pending else {
            return file.commit();
        };
        let mut pending = pending.lock().unwrap_or_else(|p| p.into_inner());
        if pending.iter().any(|f| f.target == file.target) {
            return Err(StageError::file(
                &file.target,
                "written twice in one run: give each output its own path",
            ));
        }
        pending.push(file);
        Ok(())
    }

    /// Writes `bytes` to `path` as part of the set.
    pub fn write_bytes(&self, path: &Path, bytes: &[u8]) -> Result<(), StageError> {
        self.add(StagedFile::bytes(path, bytes)?)
    }

    /// Files staged so far and not committed.
    pub fn pending(&self) -> usize {
        self.pending
            .as_ref()
            .map_or(0, |p| p.lock().unwrap_or_else(|p| p.into_inner()).len())
    }

    /// Renames every staged file into place, or none (see [`commit_all`]).
    pub fn commit(&self) -> Result<Vec<PathBuf>, StageError> {
        let Some(pending) = &self.pending else {
            return Ok(vec![]);
        };
        let files = std::mem::take(&mut *pending.lock().unwrap_or_else(|p| p.into_inner()));
        commit_all(files)
    }

    /// Drops every staged file (their temporary files are removed).
    pub fn discard(&self) {
        if let Some(pending) = &self.pending {
            pending.lock().unwrap_or_else(|p| p.into_inner()).clear();
        }
    }
}

/// Checks, without writing anything, that a file can be written at `path`: the nearest
/// existing ancestor of its directory is a directory this process can write to (probed
/// with a temporary file that is removed at once), and `path` itself is not a directory.
/// `what` says what the file is ("report.json", "the dump of stage `deskew`").
pub fn check_output_path(path: &Path, what: &str) -> Result<(), StageError> {
    let fail = |message: String| StageError::file(path, format!("{what}: {message}"));
    if path.is_dir() {
        return Err(fail("is a directory: give a file path".into()));
    }
    // The nearest ancestor that exists must be a directory (a file there is a mistake).
    let mut ancestor = parent_dir(path);
    loop {
        match std::fs::metadata(ancestor) {
            Ok(m) if m.is_dir() => break,
            Ok(_) => {
                return Err(fail(format!(
                    "{} is a file, not a directory: choose another output directory",
                    ancestor.display()
                )))
            }
            // Not there (or under a file: ENOTDIR): look one level up.
            Err(_) => match ancestor.parent() {
                Some(p) if !p.as_os_str().is_empty() => ancestor = p,
                _ => {
                    ancestor = Path::new(".");
                    break;
                }
            },
        }
    }
    if path.exists() && !path.is_file() {
        return Err(fail("exists and is not a regular file".into()));
    }
    tempfile::Builder::new()
        .prefix(&format!(".{}.probe.", process_tag()))
        .suffix(".tmp")
        .tempfile_in(ancestor)
        .map(drop)
        .map_err(|e| {
            fail(format!(
                "cannot write in {}: {e} (check its permissions and free space, or choose another output directory)",
                ancestor.display()
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut n: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        n.sort();
        n
    }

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
        assert!(names(dir.path()).is_empty(), "temporary file removed");
        write_bytes_atomic(&p, b"whole").unwrap();
        let staged = StagedFile::bytes(&dir.path().join("staged.txt"), b"abc").unwrap();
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
            names(dir.path()),
            ["out.txt", "staged.txt"],
            "dropped file removed"
        );
        assert_eq!(std::fs::read(&p).unwrap(), b"whole");
    }

    #[test]
    fn temp_names_carry_the_process() {
        let dir = tempfile::tempdir().unwrap();
        let staged = StagedFile::bytes(&dir.path().join("a.las"), b"x").unwrap();
        let name = staged.temp_path().file_name().unwrap().to_str().unwrap();
        let (pid, start) = temp_owner(name).expect("a bedscan temp name");
        assert_eq!(pid, std::process::id());
        assert_eq!(Some(start), process_start(pid));
        assert!(!owner_is_dead(pid, start), "this process is alive");
        assert!(temp_owner(".a.las.tmp").is_none());
        assert!(temp_owner("a.las").is_none());
    }

    #[test]
    fn stale_files_of_dead_processes_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        // A process that has exited: its pid is free (or reused, with another start time).
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead_pid = child.id();
        child.wait().unwrap();
        let dead = format!(".deskew.las.bedscan-{dead_pid}-12345.AbCd12.tmp");
        let own = format!(".x.las.{}.Zz9.tmp", process_tag());
        let other = ".notes.tmp".to_string();
        for n in [&dead, &own, &other] {
            std::fs::write(dir.path().join(n), b"x").unwrap();
        }
        assert_eq!(remove_stale_temp_files(dir.path()), 1);
        assert_eq!(names(dir.path()), {
            let mut v = vec![own.clone(), other.clone()];
            v.sort();
            v
        });
    }

    #[test]
    fn a_set_commits_together_or_rolls_back() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.txt");
        let blocked = dir.path().join("sub/b.txt");
        std::fs::write(&a, b"old").unwrap();
        let set = StagedOutputs::transaction();
        set.write_bytes(&a, b"new").unwrap();
        set.write_bytes(&blocked, b"new b").unwrap();
        assert!(set.write_bytes(&a, b"again").is_err(), "one path twice");
        assert_eq!(set.pending(), 2);
        // Make the second rename fail: its directory is replaced by a file.
        let staged_b_dir = dir.path().join("sub");
        let keep = dir.path().join("sub-moved");
        std::fs::rename(&staged_b_dir, &keep).unwrap();
        std::fs::write(&staged_b_dir, b"now a file").unwrap();
        let err = set.commit().unwrap_err().to_string();
        assert!(err.contains("b.txt"), "{err}");
        assert_eq!(
            std::fs::read(&a).unwrap(),
            b"old",
            "the first file rolled back"
        );
        assert!(
            !names(dir.path()).iter().any(|n| n.ends_with(".tmp")),
            "no backup left: {:?}",
            names(dir.path())
        );

        let set = StagedOutputs::transaction();
        set.write_bytes(&a, b"new").unwrap();
        set.write_bytes(&dir.path().join("c.txt"), b"c").unwrap();
        let paths = set.commit().unwrap();
        assert_eq!(paths.len(), 2);
        assert_eq!(std::fs::read(&a).unwrap(), b"new");
        assert!(!names(dir.path()).iter().any(|n| n.ends_with(".tmp")));
    }

    #[test]
    fn output_paths_are_checked_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        let under_file = check_output_path(&file.join("out/report.json"), "report.json");
        assert!(under_file
            .unwrap_err()
            .to_string()
            .contains("is a file, not a directory"));
        let is_dir = check_output_path(dir.path(), "report.json").unwrap_err();
        assert!(is_dir.to_string().contains("is a directory"), "{is_dir}");
        check_output_path(&dir.path().join("new/deeper/report.json"), "report.json").unwrap();
        assert_eq!(names(dir.path()), ["file"], "the check writes nothing");
    }
}
