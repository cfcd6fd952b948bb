//! LAS 1.4 I/O for point clouds (the `las` crate; `.laz` through its `laz` feature).
//!
//! **Writer**: point data record format 6, scale 0.0001 m, offset at the data's centre
//! (rounded to the metre). Column mapping:
//!
//! | cloud column     | LAS field                                              |
//! |------------------|--------------------------------------------------------|
//! | x, y, z          | X, Y, Z                                                |
//! | intensity        | Intensity                                              |
//! | time_s           | GPS Time (seconds on the device time line)             |
//! | label            | Classification ([`crate::labels`]: ground 2, noise 7, bed 64..69) |
//! | scan_index       | Point Source ID (low 16 bits) and extra bytes `scan_index` (u32) |
//! | alpha_deg, beam_angle_deg, range_m | extra bytes (f32)                    |
//! | beam_index, plane_id | extra bytes (u16)                                  |
//! | layer, echo      | extra bytes (u8): scan layer (multi-layer scanners), echo 1..5 |
//!
//! Extra bytes are described by an Extra Bytes VLR (user "LASF_Spec", record 4, one 192-byte
//! typed, named descriptor per field as in LAS 1.4 R15 §2.6), so CloudCompare and PDAL show
//! them as named scalar fields. Only columns the cloud has are written; a small bedscan VLR
//! (user "bedscan", record 1, JSON) records the frame and which columns exist, so a file read
//! back has exactly the columns that were written.
//!
//! **Reader**: reads any LAS/LAZ; the bedscan columns come back from the extra bytes by name
//! (other extra bytes are ignored). A file from elsewhere has intensity, time, labels and
//! scan index (from the point source id) and frame [`Frame::Unknown`].

use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::{Arc, Mutex};

use las::{Builder, Point, Transform, Vector, Vlr};
use rayon::prelude::*;

use crate::atomic::StagedFile;
use crate::cloud::{Frame, PointCloud};
use crate::error::StageError;

/// LAS coordinate scale: 0.1 mm, far below the scanner's noise.
pub const SCALE_M: f64 = 0.0001;
/// Size of one Extra Bytes descriptor (LAS 1.4 R15).
pub const DESCRIPTOR_LEN: usize = 192;
const EXTRA_BYTES_USER: &str = "LASF_Spec";
const EXTRA_BYTES_RECORD: u16 = 4;
const BEDSCAN_USER: &str = "bedscan";
const BEDSCAN_RECORD: u16 = 1;

/// Extra bytes data types (LAS 1.4 R15 table 24).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExtraType {
    U8 = 1,
    U16 = 3,
    U32 = 5,
    F32 = 9,
}

impl ExtraType {
    fn size(self) -> usize {
        match self {
            ExtraType::U8 => 1,
            ExtraType::U16 => 2,
            ExtraType::U32 | ExtraType::F32 => 4,
        }
    }
    fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(ExtraType::U8),
            3 => Some(ExtraType::U16),
            5 => Some(ExtraType::U32),
            9 => Some(ExtraType::F32),
            _ => None,
        }
    }
}

/// One extra-bytes field as described in the VLR.
#[derive(Clone, Debug, PartialEq)]
pub struct ExtraField {
    pub name: String,
    pub data_type: u8,
    pub description: String,
    /// Byte offset inside a point's extra bytes.
    pub offset: usize,
}

/// The extra fields bedscan writes, in record order: name, type, description.
const EXTRA: &[(&str, ExtraType, &str)] = &[
    ("alpha_deg", ExtraType::F32, "platform angle alpha, deg"),
    (
        "beam_angle_deg",
        ExtraType::F32,
        "SICK beam angle theta, deg",
    ),
    ("range_m", ExtraType::F32, "measured range, m"),
    ("scan_index", ExtraType::U32, "scan telegram index"),
    ("beam_index", ExtraType::U16, "beam index in its telegram"),
    ("plane_id", ExtraType::U16, "RANSAC plane, 0 = none"),
    ("layer", ExtraType::U8, "scan layer, 0 = lowest"),
    ("echo", ExtraType::U8, "echo 1..5 (DIST1..DIST5)"),
];

/// Encodes one Extra Bytes descriptor (R15 layout: reserved[2], data_type, options, name[32],
/// unused[4], no_data[8], deprecated[16], min[8], deprecated[16], max[8], deprecated[16],
/// scale f64, deprecated[16], offset f64, deprecated[16], description[32]).
pub fn encode_descriptor(name: &str, data_type: u8, description: &str) -> [u8; DESCRIPTOR_LEN] {
    let mut d = [0u8; DESCRIPTOR_LEN];
    d[2] = data_type;
    d[3] = 0; // options: no no_data, min, max, scale or offset
    let n = name.as_bytes();
    d[4..4 + n.len().min(32)].copy_from_slice(&n[..n.len().min(32)]);
    let t = description.as_bytes();
    d[160..160 + t.len().min(32)].copy_from_slice(&t[..t.len().min(32)]);
    d
}

/// Parses an Extra Bytes VLR payload into fields with their byte offsets.
pub fn parse_descriptors(data: &[u8]) -> Result<Vec<ExtraField>, String> {
    if !data.len().is_multiple_of(DESCRIPTOR_LEN) {
        return Err(format!(
            "Extra Bytes VLR has {} bytes, not a multiple of {DESCRIPTOR_LEN}",
            data.len()
        ));
    }
    let text = |b: &[u8]| {
        let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
        String::from_utf8_lossy(&b[..end]).into_owned()
    };
    let mut offset = 0;
    let mut fields = vec![];
    for d in data.chunks_exact(DESCRIPTOR_LEN) {
        let data_type = d[2];
        let size = match data_type {
            0 => d[3] as usize, // "undocumented extra bytes": options holds the size
            1 | 2 => 1,
            3 | 4 => 2,
            5 | 6 | 9 => 4,
            7 | 8 | 10 => 8,
            other => return Err(format!("Extra Bytes data type {other} is not supported")),
        };
        fields.push(ExtraField {
            name: text(&d[4..36]),
            data_type,
            description: text(&d[160..192]),
            offset,
        });
        offset += size;
    }
    Ok(fields)
}

fn present(cloud: &PointCloud) -> Vec<(&'static str, ExtraType, &'static str)> {
    EXTRA
        .iter()
        .copied()
        .filter(|(name, _, _)| match *name {
            "alpha_deg" => cloud.alpha_deg.is_some(),
            "beam_angle_deg" => cloud.beam_angle_deg.is_some(),
            "range_m" => cloud.range_m.is_some(),
            "scan_index" => cloud.scan_index.is_some(),
            "beam_index" => cloud.beam_index.is_some(),
            "plane_id" => cloud.plane_id.is_some(),
            "layer" => cloud.layer.is_some(),
            "echo" => cloud.echo.is_some(),
            _ => false,
        })
        .collect()
}

fn column_names(cloud: &PointCloud) -> Vec<&'static str> {
    let mut names = vec![];
    if cloud.intensity.is_some() {
        names.push("intensity");
    }
    if cloud.time_s.is_some() {
        names.push("time_s");
    }
    if cloud.label.is_some() {
        names.push("label");
    }
    names.extend(present(cloud).iter().map(|f| f.0));
    names
}

fn las_err(path: &Path) -> impl Fn(las::Error) -> StageError + '_ {
    move |e| StageError::file(path, e)
}

/// Writes `cloud` to a staged (not yet visible) file; `.laz` compresses. The executor commits
/// it when the run succeeded. Any I/O failure (a full disk) is an error naming `path`.
pub fn stage_las(path: &Path, cloud: &PointCloud) -> Result<StagedFile, StageError> {
    cloud
        .check_lengths()
        .map_err(|e| StageError::file(path, e))?;
    let compress = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("laz"));
    StagedFile::write(path, |file| write_las_to(file, cloud, compress))
}

/// Writes `cloud` as a complete LAS (or, with `compress`, LAZ) file into `sink`, and flushes
/// it. The first I/O error of `sink` is returned; the writer never panics on one (the `las`
/// crate's writer closes itself on drop and panics when that fails, so it only ever sees a
/// sink that stops failing after the first error, see [`Latch`]).
pub fn write_las_to<W>(sink: W, cloud: &PointCloud, compress: bool) -> Result<(), String>
where
    W: Write + Seek + Send + Sync + 'static,
{
    let sink = Latch::new(sink);
    let first_error = sink.error.clone();
    let io_error = || first_error.lock().unwrap_or_else(|p| p.into_inner()).take();
    let written = write_points(BufWriter::with_capacity(1 << 20, sink), cloud, compress);
    // The sink's own error (ENOSPC...) says more than what the las crate made of it.
    match (io_error(), written) {
        (Some(e), _) => Err(e),
        (None, r) => r,
    }
}

fn write_points<W>(
    sink: BufWriter<Latch<W>>,
    cloud: &PointCloud,
    compress: bool,
) -> Result<(), String>
where
    W: Write + Seek + Send + Sync + 'static,
{
    let extra = present(cloud);
    let extra_len: usize = extra.iter().map(|f| f.1.size()).sum();
    let err = |e: las::Error| e.to_string();

    let mut builder = Builder::from((1, 4));
    builder.point_format = las::point::Format::new(6).map_err(err)?;
    builder.point_format.extra_bytes = extra_len as u16;
    builder.point_format.is_compressed = compress;
    builder.generating_software = format!("bedscan {}", env!("CARGO_PKG_VERSION"));
    builder.system_identifier = "bedscan".into();
    let centre = cloud
        .bounds()
        .map(|(lo, hi)| (lo + hi) / 2.0)
        .unwrap_or_default();
    let axis = |c: f64| Transform {
        scale: SCALE_M,
        offset: c.round(),
    };
    builder.transforms = Vector {
        x: axis(centre.x),
        y: axis(centre.y),
        z: axis(centre.z),
    };
    if !extra.is_empty() {
        let data = extra
            .iter()
            .flat_map(|(n, t, d)| encode_descriptor(n, *t as u8, d))
            .collect();
        builder.vlrs.push(Vlr {
            user_id: EXTRA_BYTES_USER.into(),
            record_id: EXTRA_BYTES_RECORD,
            description: "Extra Bytes Record".into(),
            data,
        });
    }
    let meta = serde_json::json!({ "frame": cloud.frame, "columns": column_names(cloud) });
    builder.vlrs.push(Vlr {
        user_id: BEDSCAN_USER.into(),
        record_id: BEDSCAN_RECORD,
        description: "bedscan cloud columns".into(),
        data: meta.to_string().into_bytes(),
    });
    let header = builder.into_header().map_err(err)?;
    // The las writer closes itself when dropped and panics if that fails; past the sink (see
    // `Latch`) only these two checks of the data can make it fail, so they come first.
    if let Some((lo, hi)) = cloud.bounds() {
        let reach = i32::MAX as f64 * SCALE_M;
        for (axis, lo, hi, c) in [
            ("x", lo.x, hi.x, centre.x),
            ("y", lo.y, hi.y, centre.y),
            ("z", lo.z, hi.z, centre.z),
        ] {
            if lo - c.round() < -reach || hi - c.round() > reach {
                return Err(format!(
                    "{axis} spans {lo:.1} .. {hi:.1} m: LAS at 0.1 mm reaches only {reach:.0} m from the file's centre; crop the cloud"
                ));
            }
        }
    }
    if let Some(labels) = &cloud.label {
        let valid: Vec<bool> = (0..=255u8)
            .map(|l| las::point::Classification::new(l).is_ok())
            .collect();
        if let Some(i) = labels.iter().position(|&l| !valid[l as usize]) {
            return Err(format!(
                "point {i}: label {} is not a LAS classification",
                labels[i]
            ));
        }
    }

    // Extra bytes of every point, built in parallel (the LAS writer itself is sequential).
    let extra_bytes: Vec<u8> = (0..cloud.len())
        .into_par_iter()
        .flat_map_iter(|i| {
            let mut b = Vec::with_capacity(extra_len);
            for (name, _, _) in &extra {
                match *name {
                    "alpha_deg" => {
                        b.extend(cloud.alpha_deg.as_ref().map_or(0.0, |c| c[i]).to_le_bytes())
                    }
                    "beam_angle_deg" => b.extend(
                        cloud
                            .beam_angle_deg
                            .as_ref()
                            .map_or(0.0, |c| c[i])
                            .to_le_bytes(),
                    ),
                    "range_m" => {
                        b.extend(cloud.range_m.as_ref().map_or(0.0, |c| c[i]).to_le_bytes())
                    }
                    "scan_index" => {
                        b.extend(cloud.scan_index.as_ref().map_or(0, |c| c[i]).to_le_bytes())
                    }
                    "beam_index" => {
                        b.extend(cloud.beam_index.as_ref().map_or(0, |c| c[i]).to_le_bytes())
                    }
                    "plane_id" => {
                        b.extend(cloud.plane_id.as_ref().map_or(0, |c| c[i]).to_le_bytes())
                    }
                    "layer" => b.push(cloud.layer.as_ref().map_or(0, |c| c[i])),
                    "echo" => b.push(cloud.echo.as_ref().map_or(0, |c| c[i])),
                    _ => {}
                }
            }
            b
        })
        .collect();

    let mut writer = las::Writer::new(sink, header).map_err(err)?;
    for i in 0..cloud.len() {
        let label = cloud.label.as_ref().map_or(0, |c| c[i]);
        let point = Point {
            x: cloud.x[i] as f64,
            y: cloud.y[i] as f64,
            z: cloud.z[i] as f64,
            intensity: cloud.intensity.as_ref().map_or(0, |c| c[i]),
            return_number: 1,
            number_of_returns: 1,
            classification: las::point::Classification::new(label)
                .map_err(|e| format!("point {i}: label {label}: {e}"))?,
            point_source_id: cloud.scan_index.as_ref().map_or(0, |c| c[i] as u16),
            gps_time: Some(cloud.time_s.as_ref().map_or(0.0, |c| c[i])),
            extra_bytes: extra_bytes[i * extra_len..(i + 1) * extra_len].to_vec(),
            ..Default::default()
        };
        writer
            .write_point(point)
            .map_err(|e| format!("point {i}: {e}"))?;
    }
    // Close (header and LAZ chunk table), then flush the buffer: both can meet a full disk.
    let buffered = writer.into_inner().map_err(err)?;
    buffered.into_inner().map_err(|e| e.error().to_string())?;
    Ok(())
}

/// A sink that keeps its first I/O error and, after it, accepts and drops everything, as if
/// it were written (positions and seeks stay consistent, so the writer's arithmetic holds).
/// The `las` writer closes itself when dropped and panics if that fails: behind a latch that
/// close cannot fail, and [`write_las_to`] reports the first error instead.
struct Latch<W> {
    inner: W,
    error: Arc<Mutex<Option<String>>>,
    /// Where the writer believes it is, and the end of what it believes it wrote.
    pos: u64,
    end: u64,
}

impl<W> Latch<W> {
    fn new(inner: W) -> Self {
        Latch {
            inner,
            error: Arc::default(),
            pos: 0,
            end: 0,
        }
    }
    fn failed(&self) -> bool {
        self.error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some()
    }
    fn keep(&self, e: &std::io::Error) {
        *self.error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
    }
    fn advance(&mut self, n: usize) {
        self.pos += n as u64;
        self.end = self.end.max(self.pos);
    }
}

impl<W: Write> Write for Latch<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.failed() {
            self.advance(buf.len());
            return Ok(buf.len());
        }
        let n = self.inner.write(buf).inspect_err(|e| self.keep(e))?;
        self.advance(n);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        if self.failed() {
            return Ok(());
        }
        self.inner.flush().inspect_err(|e| self.keep(e))
    }
}

impl<W: Seek> Seek for Latch<W> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        if !self.failed() {
            self.pos = self.inner.seek(to).inspect_err(|e| self.keep(e))?;
            self.end = self.end.max(self.pos);
            return Ok(self.pos);
        }
        let base = match to {
            SeekFrom::Start(p) => p as i64,
            SeekFrom::Current(d) => self.pos as i64 + d,
            SeekFrom::End(d) => self.end as i64 + d,
        };
        self.pos = base.max(0) as u64;
        Ok(self.pos)
    }
}

/// Writes `cloud` to `path` atomically.
pub fn write_las(path: &Path, cloud: &PointCloud) -> Result<(), StageError> {
    stage_las(path, cloud)?.commit()
}

/// Reads a LAS/LAZ file into a cloud.
pub fn read_las(path: &Path) -> Result<PointCloud, StageError> {
    let file = std::fs::File::open(path)
        .map_err(|e| StageError::file(path, format!("cannot open: {e}")))?;
    let mut reader = las::Reader::new(std::io::BufReader::with_capacity(1 << 20, file))
        .map_err(las_err(path))?;
    let header = reader.header().clone();
    let vlr = |user: &str, record: u16| {
        header
            .all_vlrs()
            .find(|v| v.user_id == user && v.record_id == record)
            .map(|v| v.data.clone())
    };
    let fields = match vlr(EXTRA_BYTES_USER, EXTRA_BYTES_RECORD) {
        Some(data) => parse_descriptors(&data).map_err(|e| StageError::file(path, e))?,
        None => vec![],
    };
    let meta: Option<serde_json::Value> =
        vlr(BEDSCAN_USER, BEDSCAN_RECORD).and_then(|d| serde_json::from_slice(&d).ok());
    let columns: Option<Vec<String>> = meta
        .as_ref()
        .and_then(|m| m.get("columns"))
        .and_then(|c| serde_json::from_value(c.clone()).ok());
    let frame = meta
        .as_ref()
        .and_then(|m| m.get("frame"))
        .and_then(|f| serde_json::from_value(f.clone()).ok())
        .unwrap_or(Frame::Unknown);
    let has = |name: &str| columns.as_ref().is_none_or(|c| c.iter().any(|n| n == name));

    let data = reader.read_all().map_err(las_err(path))?;
    let mut cloud = PointCloud::from_xyz(
        frame,
        data.x().map(|v| v as f32).collect(),
        data.y().map(|v| v as f32).collect(),
        data.z().map(|v| v as f32).collect(),
    );
    if has("intensity") {
        cloud.intensity = Some(data.intensity().collect::<Vec<_>>().into());
    }
    if has("time_s") {
        cloud.time_s = data.gps_time().map(|t| t.collect::<Vec<_>>().into());
    }
    if has("label") {
        cloud.label = Some(data.classification().collect::<Vec<_>>().into());
    }
    if columns.is_none() {
        cloud.scan_index = Some(
            data.point_source_id()
                .map(u32::from)
                .collect::<Vec<_>>()
                .into(),
        );
    }

    let record_len = data.record_len();
    let extra_len = header.point_format().extra_bytes as usize;
    let extra_start = record_len - extra_len;
    let raw = data.raw_bytes();
    let field = |name: &str, ty: ExtraType| -> Result<Option<usize>, StageError> {
        match fields.iter().find(|f| f.name == name) {
            None => Ok(None),
            Some(f)
                if ExtraType::from_code(f.data_type) == Some(ty)
                    && f.offset + ty.size() <= extra_len =>
            {
                Ok(Some(extra_start + f.offset))
            }
            Some(f) => Err(StageError::file(
                path,
                format!(
                    "extra bytes field `{name}` has data type {}, expected {}",
                    f.data_type, ty as u8
                ),
            )),
        }
    };
    let column = |at: usize, size: usize| -> Vec<[u8; 4]> {
        raw.par_chunks_exact(record_len)
            .map(|r| {
                let mut b = [0u8; 4];
                b[..size].copy_from_slice(&r[at..at + size]);
                b
            })
            .collect()
    };
    let f32s = |at| {
        Some(
            column(at, 4)
                .into_iter()
                .map(f32::from_le_bytes)
                .collect::<Vec<_>>()
                .into(),
        )
    };
    let u32s = |at| {
        column(at, 4)
            .into_iter()
            .map(u32::from_le_bytes)
            .collect::<Vec<_>>()
    };
    let u16s = |at| {
        Some(
            column(at, 2)
                .into_iter()
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect::<Vec<_>>()
                .into(),
        )
    };
    if let Some(at) = field("alpha_deg", ExtraType::F32)? {
        cloud.alpha_deg = f32s(at);
    }
    if let Some(at) = field("beam_angle_deg", ExtraType::F32)? {
        cloud.beam_angle_deg = f32s(at);
    }
    if let Some(at) = field("range_m", ExtraType::F32)? {
        cloud.range_m = f32s(at);
    }
    if let Some(at) = field("scan_index", ExtraType::U32)? {
        cloud.scan_index = Some(u32s(at).into());
    }
    if let Some(at) = field("beam_index", ExtraType::U16)? {
        cloud.beam_index = u16s(at);
    }
    if let Some(at) = field("plane_id", ExtraType::U16)? {
        cloud.plane_id = u16s(at);
    }
    let u8s = |at| {
        Some(
            column(at, 1)
                .into_iter()
                .map(|b| b[0])
                .collect::<Vec<_>>()
                .into(),
        )
    };
    if let Some(at) = field("layer", ExtraType::U8)? {
        cloud.layer = u8s(at);
    }
    if let Some(at) = field("echo", ExtraType::U8)? {
        cloud.echo = u8s(at);
    }
    cloud
        .check_lengths()
        .map_err(|e| StageError::file(path, e))?;
    Ok(cloud)
}
#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    /// A disk that fills up after `room` bytes: every later write fails with ENOSPC.
    struct FullDisk {
        data: Cursor<Vec<u8>>,
        room: usize,
    }

    impl Write for FullDisk {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            let end = self.data.position() as usize + buf.len();
            if end > self.room {
                return Err(std::io::Error::from_raw_os_error(28)); // ENOSPC
            }
            self.data.write(buf)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for FullDisk {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.data.seek(pos)
        }
    }

    fn cloud(n: usize) -> PointCloud {
        let mut c = PointCloud::from_xyz(
            Frame::World,
            (0..n).map(|i| i as f32 * 0.01).collect(),
            (0..n).map(|i| (i % 7) as f32).collect(),
            vec![1.0; n],
        );
        c.scan_index = Some((0..n as u32).collect::<Vec<_>>().into());
        c
    }

    #[test]
    fn a_full_disk_is_an_error_at_every_point_of_the_file_never_a_panic() {
        let cloud = cloud(50_000);
        for compress in [false, true] {
            let roomy = FullDisk {
                data: Cursor::new(vec![]),
                room: usize::MAX,
            };
            write_las_to(roomy, &cloud, compress).unwrap();
            // In the header, in the VLRs, among the points, in the LAZ chunk table / close.
            for room in [0, 100, 375, 1000, 70_000, 400_000, 1_400_000] {
                let sink = FullDisk {
                    data: Cursor::new(vec![]),
                    room,
                };
                let result = std::panic::catch_unwind(|| write_las_to(sink, &cloud, compress));
                let result =
                    result.unwrap_or_else(|_| panic!("panicked at room {room} (laz {compress})"));
                if let Err(e) = result {
                    assert!(e.contains("No space left"), "room {room}: {e}");
                }
            }
            // Far too little room always fails.
            let sink = FullDisk {
                data: Cursor::new(vec![]),
                room: 1000,
            };
            assert!(write_las_to(sink, &cloud, compress).is_err());
        }
    }
}
