//! The segmenter plugin host: finds, loads and checks plugin libraries (ABI v1, see
//! `plugins/include/bedscan_plugin.h`), and runs their instances with every result checked.
//!
//! Loading goes through one global, mutex-guarded cache keyed by the canonical path, so a
//! library is opened once, by one thread at a time, and never unloaded (the `Library` is
//! leaked: code of an unloaded plugin could still be referenced by a descriptor or an
//! instance). Before calling anything in a plugin the host reads only the descriptor's
//! leading `abi_major`, `abi_minor`, `struct_size` and rejects a different major or a struct
//! smaller than the 1.0 descriptor. Every result is checked: label count, label codes, plane
//! values. Each failure is its own [`PluginError`] variant naming the file.
//!
//! A plugin runs either in bedscan's process ([`Plugin::create`], [`Instance`]) or, isolated,
//! in a worker child process ([`isolated::IsolatedInstance`]), where a crash, `exit()` or hang
//! of the plugin becomes a [`PluginError`] instead of the end of bedscan. Both ways run the
//! same checks on the plugin's results ([`check_result`]).

#[cfg(unix)]
pub mod isolated;
#[cfg(unix)]
mod wire;
#[cfg(unix)]
pub mod worker;

use std::collections::HashMap;
use std::ffi::{c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use bedscan_plugin::abi;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::cloud::{Frame, PointCloud};
use crate::geom::{PlaneModel, PlaneSet};
use crate::labels;

/// The environment variable listing directories searched for `name:` plugins.
pub const PLUGIN_PATH_ENV: &str = "BEDSCAN_PLUGIN_PATH";

/// Why a plugin could not be found, loaded, created or run. Every message names the file.
/// (Serializable: an isolated plugin's worker sends its errors to the host as they are.)
#[derive(Debug, thiserror::Error, Serialize, Deserialize)]
pub enum PluginError {
    #[error("plugin file {} does not exist", path.display())]
    MissingFile { path: PathBuf },
    #[error("plugin file {} is {what}, not a shared library", path.display())]
    NotAFile { path: PathBuf, what: String },
    #[error(
        "no plugin named `{name}`: looked for {file} in {searched} (set {PLUGIN_PATH_ENV} to the directories holding plugins, or give `path:`){build}"
    )]
    NameNotFound {
        name: String,
        file: String,
        searched: String,
        /// How to build it, for a plugin that ships with bedscan ([`build_hint`]); or empty.
        build: String,
    },
    #[error("invalid plugin name `{name}`: use letters, digits and `_` only")]
    BadName { name: String },
    #[error("cannot load plugin {}: {message}", path.display())]
    Load { path: PathBuf, message: String },
    #[error("{} is not a bedscan plugin: it does not export the symbol `{symbol}` ({message})", path.display())]
    MissingSymbol {
        path: PathBuf,
        symbol: String,
        message: String,
    },
    #[error(
        "plugin {} was built for plugin ABI {major}.{minor}, this bedscan supports {}.x: rebuild it against this bedscan's bedscan_plugin.h / bedscan-plugin crate",
        path.display(), abi::ABI_MAJOR
    )]
    WrongAbi {
        path: PathBuf,
        major: u32,
        minor: u32,
    },
    #[error(
        "plugin {} declares a descriptor of {found} bytes, ABI {}.{} needs at least {expected}: it was built against a broken or foreign header",
        path.display(), abi::ABI_MAJOR, abi::ABI_MINOR
    )]
    StructSize {
        path: PathBuf,
        found: u32,
        expected: usize,
    },
    #[error("plugin {} has an invalid descriptor: {what}", path.display())]
    BadDescriptor { path: PathBuf, what: String },
    #[error("plugin `{plugin}` ({}) rejected its options: {message}", path.display())]
    Create {
        path: PathBuf,
        plugin: String,
        message: String,
    },
    #[error("plugin `{plugin}` ({}) failed to segment the cloud: {message}", path.display())]
    Segment {
        path: PathBuf,
        plugin: String,
        message: String,
    },
    #[error("plugin `{plugin}` ({}) returned {got} labels for a cloud of {expected} points", path.display())]
    LabelCount {
        path: PathBuf,
        plugin: String,
        got: u64,
        expected: usize,
    },
    #[error(
        "plugin `{plugin}` ({}) returned the unknown label {label} at point {index} ({count} points in all have labels outside the set: {known})",
        path.display(), known = known_labels()
    )]
    UnknownLabel {
        path: PathBuf,
        plugin: String,
        label: u8,
        index: usize,
        count: usize,
    },
    #[error("plugin `{plugin}` ({}) returned an invalid plane {index}: {what}", path.display())]
    BadPlane {
        path: PathBuf,
        plugin: String,
        index: usize,
        what: String,
    },
    /// The isolated plugin's worker process died (signal or exit) during `during`.
    #[error(
        "plugin `{plugin}` ({}) crashed while {during}: {status}; bedscan itself is unharmed and starts the plugin afresh for the next cloud{}",
        path.display(), output_tail(output)
    )]
    Crashed {
        path: PathBuf,
        plugin: String,
        during: String,
        status: String,
        output: String,
    },
    /// The isolated plugin did not answer within the stage's `timeout_s`.
    #[error(
        "plugin `{plugin}` ({}) did not finish {during} within {seconds} s (the stage's `timeout_s`): its process was killed; raise `timeout_s` if the plugin is just slow{}",
        path.display(), output_tail(output)
    )]
    TimedOut {
        path: PathBuf,
        plugin: String,
        during: String,
        seconds: f64,
        output: String,
    },
    /// The worker process could not be started or broke the protocol.
    #[error("cannot run plugin {} in a separate process: {message}", path.display())]
    Worker { path: PathBuf, message: String },
}

/// The end of a crashed worker's stderr, as a suffix for the error message.
fn output_tail(output: &str) -> String {
    let trimmed = output.trim_end();
    if trimmed.is_empty() {
        "; it printed nothing".into()
    } else {
        format!("; the end of its output:\n{trimmed}")
    }
}

fn known_labels() -> String {
    labels::BED_LABELS
        .iter()
        .map(|(c, n)| format!("{c} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The platform file name of plugin `name`: `libbedscan_<name>.so` on Linux,
/// `libbedscan_<name>.dylib` on macOS, `bedscan_<name>.dll` on Windows. A cargo `cdylib`
/// crate whose library is named `bedscan_<name>` produces exactly this file.
pub fn plugin_file_name(name: &str) -> String {
    format!(
        "{}bedscan_{name}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )
}

/// The directories searched for `name:` plugins: those in `BEDSCAN_PLUGIN_PATH` (the
/// platform's path-list syntax, `:` on Unix), then the directory of the running executable
/// (where cargo puts the workspace's plugins next to `bedscan`). A relative entry is taken
/// from the directory the process started in ([`start_dir`]), whatever the working
/// directory is when a plugin is looked up.
pub fn search_dirs() -> Vec<PathBuf> {
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf));
    search_dirs_from(
        std::env::var_os(PLUGIN_PATH_ENV).as_deref(),
        start_dir(),
        exe_dir,
    )
}

/// [`search_dirs`] from the variable's value, the start directory and the executable's
/// directory.
fn search_dirs_from(
    plugin_path: Option<&std::ffi::OsStr>,
    start: Option<&Path>,
    exe_dir: Option<PathBuf>,
) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = plugin_path
        .map(|v| {
            std::env::split_paths(v)
                .filter(|p| !p.as_os_str().is_empty())
                .map(|p| match start {
                    Some(start) if p.is_relative() => start.join(p),
                    _ => p,
                })
                .collect()
        })
        .unwrap_or_default();
    dirs.extend(exe_dir);
    dirs
}

/// The working directory when the process started (more exactly: at the first call, which
/// `bedscan`'s `main` and the Python module's import make before anything else), against
/// which relative entries of `BEDSCAN_PLUGIN_PATH` are resolved. A later change of
/// directory (a notebook's `os.chdir`, a test's `monkeypatch.chdir`) would otherwise make a
/// relative entry find a plugin on one call and not on the next. `None` when the working
/// directory was unreadable (removed): relative entries are then left as they are.
pub fn start_dir() -> Option<&'static Path> {
    static START: OnceLock<Option<PathBuf>> = OnceLock::new();
    START
        .get_or_init(|| std::env::current_dir().ok())
        .as_deref()
}

/// How to build a plugin that ships with bedscan, for the "not found" error: the workspace's
/// plugins are crates that `cargo run` and `cargo build` (the default member, the CLI) do
/// not build; the python plugin has its own workspace (it links libpython).
pub fn build_hint(name: &str) -> Option<String> {
    let package = match name {
        "bands" => "bedscan-plugin-bands",
        "minimal" => "bedscan-plugin-minimal",
        "python" => return Some("it ships with bedscan: build it with `cargo build --release --manifest-path plugins/python/Cargo.toml --target-dir target` (docs/python.md)".into()),
        _ => return None,
    };
    Some(format!(
        "it ships with bedscan: build it with `cargo build --release -p {package}` (or `cargo build --release --workspace`), which puts it next to target/release/bedscan"
    ))
}

/// Finds plugin `name` in `dirs` (first match wins).
pub fn resolve_name(name: &str, dirs: &[PathBuf]) -> Result<PathBuf, PluginError> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err(PluginError::BadName { name: name.into() });
    }
    let file = plugin_file_name(name);
    dirs.iter()
        .map(|d| d.join(&file))
        .find(|p| p.is_file())
        .ok_or_else(|| PluginError::NameNotFound {
            name: name.into(),
            file: file.clone(),
            build: build_hint(name).map_or(String::new(), |h| format!("; {h}")),
            searched: if dirs.is_empty() {
                "no directory".into()
            } else {
                dirs.iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        })
}

/// What a plugin's descriptor says about it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PluginInfo {
    /// Canonical path of the library.
    pub path: PathBuf,
    pub name: String,
    pub version: String,
    pub description: String,
    pub abi_minor: u32,
    /// The plugin returns plane models (`BEDSCAN_PLUGIN_RETURNS_PLANES`).
    pub returns_planes: bool,
    /// The plugin wants `pipeline_dir` in its options (`BEDSCAN_PLUGIN_WANTS_PIPELINE_DIR`).
    pub wants_pipeline_dir: bool,
}

/// The options a plugin's `create` gets: the stage's, plus `pipeline_dir` (the directory of
/// the pipeline file, `.` when there is none) for a plugin that asks for it.
pub fn plugin_options(
    info: &PluginInfo,
    options: &serde_json::Value,
    pipeline_dir: Option<&Path>,
) -> Result<serde_json::Value, PluginError> {
    let mut options = options.clone();
    if info.wants_pipeline_dir {
        if let Some(map) = options.as_object_mut() {
            if map.contains_key("pipeline_dir") {
                return Err(PluginError::Create {
                    path: info.path.clone(),
                    plugin: info.name.clone(),
                    message: "option `pipeline_dir` is bedscan's (the directory of the pipeline file): remove it".into(),
                });
            }
            let dir = pipeline_dir.unwrap_or(Path::new("."));
            map.insert(
                "pipeline_dir".into(),
                serde_json::Value::String(dir.display().to_string()),
            );
        }
    }
    Ok(options)
}

/// A loaded, checked plugin library. Lives for the rest of the process.
#[derive(Debug)]
pub struct Plugin {
    pub info: PluginInfo,
    create: abi::CreateFn,
    segment: abi::SegmentFn,
    free_segmentation: abi::FreeSegmentationFn,
    destroy: abi::DestroyFn,
    last_error: abi::LastErrorFn,
}

impl std::ops::Deref for Plugin {
    type Target = PluginInfo;
    fn deref(&self) -> &PluginInfo {
        &self.info
    }
}

fn cache() -> &'static Mutex<HashMap<PathBuf, Arc<Plugin>>> {
    static CACHE: OnceLock<Mutex<HashMap<PathBuf, Arc<Plugin>>>> = OnceLock::new();
    CACHE.get_or_init(Default::default)
}

/// Checks that `path` is a regular file (following symlinks): a missing file, a directory or
/// an unreadable path each get their own error.
pub fn check_file(path: &Path) -> Result<(), PluginError> {
    match std::fs::metadata(path) {
        Ok(meta) if meta.is_file() => Ok(()),
        Ok(meta) => Err(PluginError::NotAFile {
            path: path.into(),
            what: if meta.is_dir() {
                "a directory".into()
            } else {
                "not a regular file (a device, FIFO or socket)".into()
            },
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(PluginError::MissingFile { path: path.into() })
        }
        Err(e) => Err(PluginError::Load {
            path: path.into(),
            message: e.to_string(),
        }),
    }
}

/// Loads the plugin at `path` (or returns the already loaded one). Only this file is opened.
pub fn load(path: &Path) -> Result<Arc<Plugin>, PluginError> {
    check_file(path)?;
    let canonical = path.canonicalize().map_err(|e| PluginError::Load {
        path: path.into(),
        message: e.to_string(),
    })?;
    // One loader at a time: dlopen runs the library's initialisers, and the cache must not
    // load one file twice.
    let mut loaded = cache().lock().unwrap_or_else(|e| e.into_inner());
    if let Some(plugin) = loaded.get(&canonical) {
        return Ok(plugin.clone());
    }
    let plugin = Arc::new(open(&canonical)?);
    loaded.insert(canonical, plugin.clone());
    Ok(plugin)
}

fn open(path: &Path) -> Result<Plugin, PluginError> {
    let library = open_library(path)?;
    // Never unloaded: see the module docs.
    let library: &'static libloading::Library = Box::leak(Box::new(library));
    // SAFETY: the symbol's type is the ABI's entry point type; a library exporting the name
    // with another type breaks the ABI contract, which the header states.
    let entry: abi::EntryFn = unsafe { library.get::<abi::EntryFn>(abi::SYMBOL) }
        .map(|s| *s)
        .map_err(|e| PluginError::MissingSymbol {
            path: path.into(),
            symbol: symbol_name().into(),
            message: error_chain(&e),
        })?;
    // SAFETY: calling the entry point is what the ABI defines; it takes no arguments.
    let descriptor = unsafe { entry() };
    if descriptor.is_null() {
        return Err(PluginError::BadDescriptor {
            path: path.into(),
            what: format!("{}() returned NULL", symbol_name()),
        });
    }
    // Read only the leading fields every version has before trusting the rest.
    // SAFETY: every descriptor version starts with these three u32s.
    let header = unsafe { std::ptr::read(descriptor as *const abi::Header) };
    if header.abi_major != abi::ABI_MAJOR {
        return Err(PluginError::WrongAbi {
            path: path.into(),
            major: header.abi_major,
            minor: header.abi_minor,
        });
    }
    let needed = std::mem::size_of::<abi::PluginV1>();
    if (header.struct_size as usize) < needed {
        return Err(PluginError::StructSize {
            path: path.into(),
            found: header.struct_size,
            expected: needed,
        });
    }
    // SAFETY: the plugin declares a descriptor at least as large as the 1.0 layout.
    let d = unsafe { std::ptr::read(descriptor) };
    let bad = |what: &str| PluginError::BadDescriptor {
        path: path.into(),
        what: what.into(),
    };
    let text = |ptr: *const std::ffi::c_char,
                field: &str,
                required: bool|
     -> Result<String, PluginError> {
        if ptr.is_null() {
            return if required {
                Err(bad(&format!("`{field}` is NULL")))
            } else {
                Ok(String::new())
            };
        }
        // SAFETY: the ABI says these are NUL-terminated strings living as long as the library.
        unsafe { CStr::from_ptr(ptr) }
            .to_str()
            .map(str::to_owned)
            .map_err(|_| bad(&format!("`{field}` is not UTF-8")))
    };
    let name = text(d.name, "name", true)?;
    if name.is_empty() {
        return Err(bad("`name` is empty"));
    }
    Ok(Plugin {
        info: PluginInfo {
            path: path.into(),
            version: text(d.version, "version", true)?,
            description: text(d.description, "description", false)?,
            name,
            abi_minor: d.abi_minor,
            returns_planes: d.flags & abi::RETURNS_PLANES != 0,
            wants_pipeline_dir: d.flags & abi::WANTS_PIPELINE_DIR != 0,
        },
        create: d.create.ok_or_else(|| bad("`create` is NULL"))?,
        segment: d.segment.ok_or_else(|| bad("`segment` is NULL"))?,
        free_segmentation: d
            .free_segmentation
            .ok_or_else(|| bad("`free_segmentation` is NULL"))?,
        destroy: d.destroy.ok_or_else(|| bad("`destroy` is NULL"))?,
        last_error: d.last_error.ok_or_else(|| bad("`last_error` is NULL"))?,
    })
}

/// An error with its sources: libloading's `Display` is only "dlopen failed"; the loader's
/// reason (missing dependency, wrong ELF class, undefined symbol) is its source.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let part = s.to_string();
        if !text.contains(&part) {
            text = format!("{text}: {part}");
        }
        source = s.source();
    }
    text
}

fn symbol_name() -> &'static str {
    std::str::from_utf8(&abi::SYMBOL[..abi::SYMBOL.len() - 1]).expect("ASCII")
}

fn open_library(path: &Path) -> Result<libloading::Library, PluginError> {
    let err = |e: libloading::Error| PluginError::Load {
        path: path.into(),
        message: error_chain(&e),
    };
    // RTLD_NOW: a plugin with unresolved symbols (stale against its dependencies) fails here
    // with the loader's message instead of crashing at its first call.
    #[cfg(unix)]
    {
        use libloading::os::unix::{Library, RTLD_LOCAL, RTLD_NOW};
        // SAFETY: loading runs the library's initialisers; that is inherent to plugins.
        unsafe { Library::open(Some(path), RTLD_NOW | RTLD_LOCAL) }
            .map(Into::into)
            .map_err(err)
    }
    #[cfg(not(unix))]
    {
        // SAFETY: as above.
        unsafe { libloading::Library::new(path) }.map_err(err)
    }
}

/// The raw instance pointer. The plugin ABI allows an instance to be used from any thread,
/// one call at a time; [`Instance`] serialises calls with a mutex.
struct RawInstance(*mut c_void);
// SAFETY: see above: the ABI promises instances are not tied to the creating thread.
unsafe impl Send for RawInstance {}

/// A plugin instance made from a stage's options. Destroyed on drop.
pub struct Instance {
    plugin: Arc<Plugin>,
    raw: Mutex<RawInstance>,
}

impl std::fmt::Debug for Instance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Instance")
            .field("plugin", &self.plugin.name)
            .finish()
    }
}

/// What a plugin returned, checked.
#[derive(Clone, Debug)]
pub struct Segmented {
    /// One valid label per point.
    pub labels: Vec<u8>,
    /// Plane models (only from a plugin with `returns_planes`), with the label of each.
    pub planes: Vec<(PlaneModel, u8)>,
}

impl Plugin {
    /// Builds an instance from the stage options as a JSON object.
    pub fn create(self: &Arc<Self>, params: &serde_json::Value) -> Result<Instance, PluginError> {
        let json = CString::new(params.to_string()).expect("serde_json escapes NUL");
        // SAFETY: create takes a NUL-terminated string borrowed for the call.
        let raw = unsafe { (self.create)(json.as_ptr()) };
        if raw.is_null() {
            let message = self.error_text(std::ptr::null_mut());
            return Err(PluginError::Create {
                path: self.path.clone(),
                plugin: self.name.clone(),
                message,
            });
        }
        Ok(Instance {
            plugin: self.clone(),
            raw: Mutex::new(RawInstance(raw)),
        })
    }

    fn error_text(&self, instance: *mut c_void) -> String {
        // SAFETY: last_error accepts NULL or an instance of this plugin.
        let ptr = unsafe { (self.last_error)(instance) };
        if ptr.is_null() {
            return "(the plugin gave no message)".into();
        }
        // SAFETY: a NUL-terminated string valid until the next call, per the ABI.
        unsafe { CStr::from_ptr(ptr) }
            .to_string_lossy()
            .into_owned()
    }
}

impl Instance {
    pub fn plugin(&self) -> &Arc<Plugin> {
        &self.plugin
    }

    /// Runs the plugin on `cloud` (with the upstream `planes`, if any) and checks the result.
    pub fn segment(
        &self,
        cloud: &PointCloud,
        planes: Option<&PlaneSet>,
    ) -> Result<Segmented, PluginError> {
        let input_planes: Vec<abi::Plane> = planes
            .map(|s| s.planes.iter().map(to_abi_plane).collect())
            .unwrap_or_default();
        let raw_cloud = abi_cloud(cloud, &input_planes);
        // SAFETY: the columns live in `cloud` (and `input_planes`) for the whole call.
        unsafe {
            self.segment_raw(&raw_cloud, |out| {
                check_result(
                    &self.plugin.info,
                    &RawResult::borrow(out, cloud.len()),
                    cloud,
                )
            })
        }
        .and_then(|checked| checked)
    }

    /// Calls the plugin's `segment` on `raw_cloud`, hands its result to `take` and frees it.
    ///
    /// # Safety
    /// Every pointer in `raw_cloud` must be valid for `len` values for the whole call.
    pub(crate) unsafe fn segment_raw<R>(
        &self,
        raw_cloud: &abi::Cloud,
        take: impl FnOnce(&abi::Segmentation) -> R,
    ) -> Result<R, PluginError> {
        let plugin = &*self.plugin;
        let raw = self.raw.lock().unwrap_or_else(|e| e.into_inner());
        let mut out = abi::Segmentation::empty();
        // SAFETY: the caller keeps the columns alive; the instance is ours and the mutex keeps
        // calls on it one at a time.
        let status = unsafe { (plugin.segment)(raw.0, raw_cloud, &mut out) };
        if status != 0 {
            return Err(PluginError::Segment {
                path: plugin.path.clone(),
                plugin: plugin.name.clone(),
                message: plugin.error_text(raw.0),
            });
        }
        let taken = take(&out);
        // SAFETY: a successful segment's buffers go back to the plugin exactly once, whether
        // or not the result passed the checks.
        unsafe { (plugin.free_segmentation)(raw.0, &mut out) };
        Ok(taken)
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        let raw = self.raw.get_mut().unwrap_or_else(|e| e.into_inner());
        // SAFETY: the instance was made by this plugin's create and is destroyed once.
        unsafe { (self.plugin.destroy)(raw.0) };
    }
}

/// The ABI view of a cloud: pointers into its columns (null for absent ones) and `planes`.
fn abi_cloud(cloud: &PointCloud, planes: &[abi::Plane]) -> abi::Cloud {
    abi::Cloud {
        struct_size: std::mem::size_of::<abi::Cloud>() as u32,
        frame: frame_code(cloud.frame),
        len: cloud.len() as u64,
        x: cloud.x.as_ptr(),
        y: cloud.y.as_ptr(),
        z: cloud.z.as_ptr(),
        intensity: opt(&cloud.intensity),
        time_s: opt(&cloud.time_s),
        alpha_deg: opt(&cloud.alpha_deg),
        beam_angle_deg: opt(&cloud.beam_angle_deg),
        range_m: opt(&cloud.range_m),
        scan_index: opt(&cloud.scan_index),
        beam_index: opt(&cloud.beam_index),
        label: opt(&cloud.label),
        plane_id: opt(&cloud.plane_id),
        planes: if planes.is_empty() {
            std::ptr::null()
        } else {
            planes.as_ptr()
        },
        plane_count: planes.len() as u64,
    }
}

/// A plugin's result before the checks: its labels (`None` when it returned a null pointer)
/// with the count it claimed, and its planes. Borrowed from the plugin's buffers in process,
/// owned when it came from an isolated worker.
pub(crate) struct RawResult<'a> {
    pub labels: Option<std::borrow::Cow<'a, [u8]>>,
    pub label_count: u64,
    pub planes: std::borrow::Cow<'a, [abi::Plane]>,
}

impl<'a> RawResult<'a> {
    /// Borrows what a successful `segment` put in `out` for a cloud of `n` points. Labels
    /// are read only when the plugin claims `n` of them (the checks need nothing else of a
    /// wrong-length result, and a wrong count may not even describe the buffer).
    pub(crate) fn borrow(out: &'a abi::Segmentation, n: usize) -> Self {
        let labels = if out.labels.is_null() {
            None
        } else if out.label_count == n as u64 {
            // SAFETY: the plugin returned `n` labels behind a non-null pointer.
            Some(unsafe { std::slice::from_raw_parts(out.labels, n) }.into())
        } else {
            Some((&[][..]).into())
        };
        let planes: &[abi::Plane] = if out.plane_count == 0 || out.planes.is_null() {
            &[]
        } else {
            // SAFETY: `plane_count` planes behind a non-null pointer, per the ABI.
            unsafe { std::slice::from_raw_parts(out.planes, out.plane_count as usize) }
        };
        RawResult {
            labels,
            label_count: out.label_count,
            planes: planes.into(),
        }
    }
}

/// Checks a plugin's result against `cloud`: one label of the set per point, valid planes
/// only from a plugin that declares them.
pub(crate) fn check_result(
    plugin: &PluginInfo,
    out: &RawResult<'_>,
    cloud: &PointCloud,
) -> Result<Segmented, PluginError> {
    let n = cloud.len();
    let labels = match &out.labels {
        Some(labels) if out.label_count == n as u64 && labels.len() == n => labels,
        _ => {
            return Err(PluginError::LabelCount {
                path: plugin.path.clone(),
                plugin: plugin.name.clone(),
                got: if out.labels.is_none() {
                    0
                } else {
                    out.label_count
                },
                expected: n,
            })
        }
    };
    let labels: Vec<u8> = labels.to_vec();
    let mut valid = [false; 256];
    for (code, _) in labels::BED_LABELS {
        valid[*code as usize] = true;
    }
    let bad = labels.iter().filter(|&&l| !valid[l as usize]).count();
    if bad > 0 {
        let index = labels
            .iter()
            .position(|&l| !valid[l as usize])
            .expect("bad > 0");
        return Err(PluginError::UnknownLabel {
            path: plugin.path.clone(),
            plugin: plugin.name.clone(),
            label: labels[index],
            index,
            count: bad,
        });
    }
    let raw_planes: &[abi::Plane] = &out.planes;
    let bad_plane = |index: usize, what: String| PluginError::BadPlane {
        path: plugin.path.clone(),
        plugin: plugin.name.clone(),
        index,
        what,
    };
    if !raw_planes.is_empty() && !plugin.returns_planes {
        return Err(bad_plane(
            0,
            "the plugin returned planes but does not declare BEDSCAN_PLUGIN_RETURNS_PLANES".into(),
        ));
    }
    let mut planes = Vec::with_capacity(raw_planes.len());
    for (i, p) in raw_planes.iter().enumerate() {
        let normal = Vector3::from(p.normal);
        let norm = normal.norm();
        let finite = p
            .normal
            .iter()
            .chain(&p.centroid)
            .chain([&p.offset, &p.rms_m])
            .all(|v| v.is_finite());
        if !finite {
            return Err(bad_plane(i, "a non-finite value".into()));
        }
        if (norm - 1.0).abs() > 1e-6 {
            return Err(bad_plane(i, format!("the normal has length {norm}, not 1")));
        }
        if !valid[p.label as usize] {
            return Err(bad_plane(i, format!("unknown label {}", p.label)));
        }
        planes.push((plane_model(p, cloud, &labels), p.label));
    }
    Ok(Segmented { labels, planes })
}

/// A shared `PlaneModel` from an ABI plane: in-plane axes from the normal, extent from the
/// points carrying the plane's label (0 when it has none).
fn plane_model(p: &abi::Plane, cloud: &PointCloud, labels: &[u8]) -> PlaneModel {
    let normal = Vector3::from(p.normal);
    // The coordinate axis least aligned with the normal gives a well-conditioned cross product.
    let helper = if normal.x.abs() < 0.6 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = normal.cross(&helper).normalize();
    let v = normal.cross(&u);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    if p.label != labels::NEVER_CLASSIFIED {
        for (i, _) in labels.iter().enumerate().filter(|(_, &l)| l == p.label) {
            let q = cloud.point(i);
            for (k, axis) in [u, v].iter().enumerate() {
                let t = axis.dot(&q);
                lo[k] = lo[k].min(t);
                hi[k] = hi[k].max(t);
            }
        }
    }
    let extent = |k: usize| if hi[k] >= lo[k] { hi[k] - lo[k] } else { 0.0 };
    PlaneModel {
        normal,
        offset: p.offset,
        inliers: p.inliers as usize,
        rms_m: p.rms_m,
        centroid: Vector3::from(p.centroid),
        extent_m: [extent(0), extent(1)],
        axes: [u, v],
    }
}

fn to_abi_plane(p: &PlaneModel) -> abi::Plane {
    abi::Plane {
        normal: p.normal.into(),
        offset: p.offset,
        centroid: p.centroid.into(),
        rms_m: p.rms_m,
        inliers: p.inliers as u64,
        label: labels::NEVER_CLASSIFIED,
        reserved: [0; 7],
    }
}

/// A column's data pointer, or null when the cloud lacks it.
fn opt<T>(column: &Option<crate::cloud::Column<T>>) -> *const T {
    column.as_ref().map_or(std::ptr::null(), |c| c.as_ptr())
}

fn frame_code(frame: Frame) -> u32 {
    match frame {
        Frame::Lidar => abi::frame::LIDAR,
        Frame::Rotation => abi::frame::ROTATION,
        Frame::World => abi::frame::WORLD,
        Frame::Unknown => abi::frame::UNKNOWN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_plugin_path_entries_are_taken_from_the_start_directory() {
        let path = std::env::join_paths(["target/debug", "/opt/plugins", ""]).unwrap();
        let dirs = search_dirs_from(
            Some(&path),
            Some(Path::new("/work/repo")),
            Some(PathBuf::from("/usr/bin")),
        );
        assert_eq!(
            dirs,
            [
                PathBuf::from("/work/repo/target/debug"),
                PathBuf::from("/opt/plugins"),
                PathBuf::from("/usr/bin"),
            ]
        );
        // Without a start directory (it was removed) they stay relative.
        let dirs = search_dirs_from(Some(std::ffi::OsStr::new("plugins")), None, None);
        assert_eq!(dirs, [PathBuf::from("plugins")]);
        assert_eq!(search_dirs_from(None, None, None), Vec::<PathBuf>::new());
    }

    #[test]
    fn labels_of_the_abi_are_the_label_set() {
        let mut abi_labels = abi::label::ALL.to_vec();
        let mut ours: Vec<u8> = labels::BED_LABELS.iter().map(|(c, _)| *c).collect();
        abi_labels.sort();
        ours.sort();
        assert_eq!(abi_labels, ours);
    }

    #[test]
    fn name_resolution_follows_the_file_name_convention() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let file = plugin_file_name("demo");
        assert!(file.contains("bedscan_demo"));
        std::fs::write(b.path().join(&file), b"").unwrap();
        let dirs = vec![a.path().to_path_buf(), b.path().to_path_buf()];
        assert_eq!(resolve_name("demo", &dirs).unwrap(), b.path().join(&file));
        // Earlier directories win.
        std::fs::write(a.path().join(&file), b"").unwrap();
        assert_eq!(resolve_name("demo", &dirs).unwrap(), a.path().join(&file));
        let missing = resolve_name("other", &dirs).unwrap_err();
        let text = missing.to_string();
        assert!(matches!(missing, PluginError::NameNotFound { .. }));
        assert!(
            text.contains(&plugin_file_name("other"))
                && text.contains(&a.path().display().to_string())
                && !text.contains("ships with bedscan"),
            "{text}"
        );
        // A plugin that ships with bedscan but is not built: the error says how to build it.
        let text = resolve_name("bands", &dirs).unwrap_err().to_string();
        assert!(
            text.ends_with("; it ships with bedscan: build it with `cargo build --release -p bedscan-plugin-bands` (or `cargo build --release --workspace`), which puts it next to target/release/bedscan"),
            "{text}"
        );
        assert!(matches!(
            resolve_name("../evil", &dirs),
            Err(PluginError::BadName { .. })
        ));
    }

    #[test]
    fn a_file_that_is_not_a_library_is_a_load_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(plugin_file_name("garbage"));
        std::fs::write(&path, b"this is not an ELF file").unwrap();
        let err = load(&path).unwrap_err();
        assert!(matches!(err, PluginError::Load { .. }), "{err}");
        assert!(err.to_string().contains("libbedscan_garbage"), "{err}");
        let err = load(&dir.path().join("nope.so")).unwrap_err();
        assert!(matches!(err, PluginError::MissingFile { .. }), "{err}");
        assert!(err.to_string().contains("nope.so"));
    }
}
