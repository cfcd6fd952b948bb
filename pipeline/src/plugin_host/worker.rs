//! The worker process of an isolated plugin (see [`super::isolated`]): the `main` of a
//! program the host starts with a Unix socket as its stdin. It loads the plugin in its own
//! process, with the same checks as in bedscan, and answers the host's requests one by one.
//! When the socket closes it destroys the instance and exits 0.

use std::os::fd::{AsFd, AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::net::UnixStream;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use bedscan_plugin::abi;

use super::wire::{self, Column, RecvError, Reply, Request, SegmentRequest, WirePlane};
use super::{Instance, Plugin, PluginError, RawResult};

/// Runs the worker until the host closes the socket on stdin. For a program's `main`.
pub fn main() -> ExitCode {
    ExitCode::from(serve())
}

/// [`main`] as a plain exit status, for an embedding that ends the process itself (the
/// Python bindings' worker runs inside an interpreter).
pub fn serve() -> u8 {
    let stdin = std::io::stdin();
    let is_socket = rustix::fs::fstat(stdin.as_fd())
        .map(|s| rustix::fs::FileType::from_raw_mode(s.st_mode) == rustix::fs::FileType::Socket)
        .unwrap_or(false);
    if !is_socket {
        eprintln!(
            "this is bedscan's plugin worker: bedscan starts it for `isolation: process` plugins; it is not run by hand"
        );
        return 2;
    }
    // SAFETY: fd 0 is a socket (checked) that nothing else in this process uses.
    let sock = unsafe { UnixStream::from_raw_fd(stdin.as_fd().as_raw_fd()) };
    watch_parent();
    let mut worker = State::default();
    loop {
        let (request, _, fd) = match wire::recv::<Request>(&sock, None, 0) {
            Ok(message) => message,
            Err(RecvError::Closed) => return 0,
            Err(e) => {
                eprintln!("bedscan plugin worker: cannot read the host's request: {e:?}");
                return 3;
            }
        };
        let (reply, payload) = worker.handle(request, fd);
        if wire::send(&sock, &reply, &payload, None).is_err() {
            // The host is gone: nothing left to answer.
            return 0;
        }
    }
}

/// Ends the worker when bedscan dies while the plugin is busy (a hang): a reparented worker
/// has lost its host.
fn watch_parent() {
    let parent = std::os::unix::process::parent_id();
    let _ = std::thread::Builder::new()
        .name("watch-host".into())
        .spawn(move || loop {
            std::thread::sleep(Duration::from_millis(500));
            if std::os::unix::process::parent_id() != parent {
                std::process::exit(4);
            }
        });
}

#[derive(Default)]
struct State {
    plugin: Option<Arc<Plugin>>,
    instance: Option<Instance>,
}

impl State {
    fn handle(&mut self, request: Request, fd: Option<OwnedFd>) -> (Reply, Vec<u8>) {
        let reply = match request {
            Request::Hello { .. } => Reply::Ready {
                protocol: wire::PROTOCOL,
                version: env!("CARGO_PKG_VERSION").into(),
            },
            Request::Load { path } => match super::load(&path) {
                Ok(plugin) => {
                    let info = plugin.info.clone();
                    self.plugin = Some(plugin);
                    Reply::Loaded(info)
                }
                Err(e) => Reply::Failed(e),
            },
            Request::Create { options } => match &self.plugin {
                None => Reply::Failed(out_of_turn("create before load")),
                Some(plugin) => {
                    // The old instance (if any) goes first: one instance per worker.
                    self.instance = None;
                    match plugin.create(&options) {
                        Ok(instance) => {
                            self.instance = Some(instance);
                            Reply::Created
                        }
                        Err(e) => Reply::Failed(e),
                    }
                }
            },
            Request::Segment(request) => match (&self.instance, fd) {
                (Some(instance), Some(fd)) => return segment(instance, &request, fd),
                (None, _) => Reply::Failed(out_of_turn("segment before create")),
                (_, None) => Reply::Failed(out_of_turn("segment without shared memory")),
            },
        };
        (reply, vec![])
    }
}

fn out_of_turn(what: &str) -> PluginError {
    PluginError::Worker {
        path: Default::default(),
        message: format!("the host sent {what}"),
    }
}

/// A read-only mapping of the host's shared memory.
struct Mapping {
    ptr: *mut std::ffi::c_void,
    len: usize,
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `segment`.
        let _ = unsafe { rustix::mm::munmap(self.ptr, self.len) };
    }
}

fn segment(instance: &Instance, request: &SegmentRequest, fd: OwnedFd) -> (Reply, Vec<u8>) {
    let fail = |message: String| {
        (
            Reply::Failed(PluginError::Worker {
                path: instance.plugin().path.clone(),
                message,
            }),
            vec![],
        )
    };
    let (Ok(len), Ok(map_len)) = (
        usize::try_from(request.len),
        usize::try_from(request.map_len),
    ) else {
        return fail("the cloud does not fit this process's address space".into());
    };
    // Every column must lie inside the mapping, aligned for its type.
    for (column, offset) in &request.columns {
        let end = column
            .width()
            .checked_mul(request.len)
            .and_then(|b| b.checked_add(*offset));
        if end.is_none_or(|e| e > request.map_len) || offset % column.width() != 0 {
            return fail(format!("column {column:?} lies outside the shared memory"));
        }
    }
    let mapping = if map_len == 0 {
        None
    } else {
        // SAFETY: a read-only shared mapping of the host's file, unmapped when dropped.
        match unsafe {
            rustix::mm::mmap(
                std::ptr::null_mut(),
                map_len,
                rustix::mm::ProtFlags::READ,
                rustix::mm::MapFlags::SHARED,
                &fd,
                0,
            )
        } {
            Ok(ptr) => Some(Mapping { ptr, len: map_len }),
            Err(e) => return fail(format!("cannot map the shared memory: {e}")),
        }
    };
    let base = mapping
        .as_ref()
        .map_or(std::ptr::null(), |m| m.ptr as *const u8);
    let column = |wanted: Column| -> *const u8 {
        request
            .columns
            .iter()
            .find(|(c, _)| *c == wanted)
            // SAFETY: checked above to lie inside the mapping.
            .map_or(std::ptr::null(), |(_, offset)| unsafe {
                base.add(*offset as usize)
            })
    };
    let planes: Vec<abi::Plane> = request.planes.iter().map(abi::Plane::from).collect();
    let raw_cloud = abi::Cloud {
        struct_size: std::mem::size_of::<abi::Cloud>() as u32,
        frame: request.frame,
        len: request.len,
        x: column(Column::X).cast(),
        y: column(Column::Y).cast(),
        z: column(Column::Z).cast(),
        intensity: column(Column::Intensity).cast(),
        time_s: column(Column::TimeS).cast(),
        alpha_deg: column(Column::AlphaDeg).cast(),
        beam_angle_deg: column(Column::BeamAngleDeg).cast(),
        range_m: column(Column::RangeM).cast(),
        scan_index: column(Column::ScanIndex).cast(),
        beam_index: column(Column::BeamIndex).cast(),
        label: column(Column::Label).cast(),
        plane_id: column(Column::PlaneId).cast(),
        planes: if planes.is_empty() {
            std::ptr::null()
        } else {
            planes.as_ptr()
        },
        plane_count: planes.len() as u64,
    };
    if len > 0
        && [raw_cloud.x, raw_cloud.y, raw_cloud.z]
            .iter()
            .any(|p| p.is_null())
    {
        return fail("the host sent no x, y or z column".into());
    }
    // SAFETY: every column pointer is inside the mapping, which lives until the end of this
    // function, with `len` values each (checked above).
    let result = unsafe {
        instance.segment_raw(&raw_cloud, |out| {
            let raw = RawResult::borrow(out, len);
            (
                raw.labels.as_ref().map(|l| l.to_vec()),
                raw.label_count,
                raw.planes.iter().map(WirePlane::from).collect::<Vec<_>>(),
            )
        })
    };
    drop(mapping);
    match result {
        Ok((labels, label_count, planes)) => (
            Reply::Segmented {
                labels_present: labels.is_some(),
                label_count,
                planes,
            },
            labels.unwrap_or_default(),
        ),
        Err(e) => (Reply::Failed(e), vec![]),
    }
}
