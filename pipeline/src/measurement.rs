//! The bed measurement: the figures the robot needs, with the exact keys of frames.md and the
//! report contract (`a_mm` ... `omega_deg`, `repark`, `sigma`). The simulator's truth.json
//! uses the same [`BedFigures`] keys.

use serde::{Deserialize, Serialize};

/// The bed's corners and size, millimetres and degrees, in W.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct BedFigures {
    /// Inner front-left bottom corner.
    pub a_mm: [f64; 3],
    /// Inner rear-left bottom corner.
    pub b_mm: [f64; 3],
    /// Inner rear-right bottom corner.
    pub c_mm: [f64; 3],
    /// Inner front-right bottom corner.
    pub d_mm: [f64; 3],
    /// (|AB| + |DC|) / 2.
    pub length_mm: f64,
    /// (|AD| + |BC|) / 2.
    pub width_mm: f64,
    /// Median over the four walls of the board top above the floor plane.
    pub height_mm: f64,
    /// Signed angle from +y to line AB about +z, as a line, in (-90, 90].
    pub omega_deg: f64,
}

/// A measurement: the figures, their 1-sigma, the repark decision and quality figures.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Measurement {
    #[serde(flatten)]
    pub figures: BedFigures,
    /// True when |omega| exceeds the truck type's threshold.
    pub repark: bool,
    /// 1-sigma uncertainty of every figure (same keys).
    pub sigma: BedFigures,
    /// Which segmenter / stage produced it.
    #[serde(default)]
    pub source: String,
    /// Points and RMS per surface, per-wall heights, sanity checks.
    #[serde(default)]
    pub quality: serde_json::Value,
}
