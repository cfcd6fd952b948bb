//! Per-telegram facts of a decoded scanner capture, for stages that need more than the
//! per-beam columns: the deskew stage samples the telegram encoder block at the telegram
//! stamps and names the telegram a problem comes from. The cloud's `scan_index` column
//! indexes [`ScanTable::scans`].

/// One scan telegram kept by the decoder.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanInfo {
    /// 0-based index of the telegram (frame) in the capture stream.
    pub telegram_index: u64,
    /// Byte offset of the frame in the capture stream.
    pub byte_offset: u64,
    /// The telegram's "time since start-up" on the unwrapped time line, seconds.
    pub time_s: f64,
    /// Time between two beams used for this telegram, seconds.
    pub beam_dt_s: f64,
    /// Encoder 0 position, unwrapped ticks (`None`: no encoder block).
    pub encoder_ticks: Option<i64>,
    /// Scan layer of the telegram (0 for a single-plane scanner; multi-layer scanners send
    /// one telegram per layer, numbered by ascending elevation).
    pub layer: u8,
    /// Elevation of the telegram's beams above the scan plane y0-z0, toward +x0, degrees
    /// (frames.md "Multi-layer scanners"): 0 for a single-plane scanner.
    pub elevation_deg: f64,
}

/// Every scan telegram of a capture, in stream order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanTable {
    pub scans: Vec<ScanInfo>,
    /// Measured scan period (median stamp step per scan-counter step), seconds; `None`
    /// with fewer than two scans.
    pub median_period_s: Option<f64>,
}
