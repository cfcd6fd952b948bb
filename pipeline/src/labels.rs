//! Point labels, stored as LAS classification codes so a dump opens in CloudCompare with
//! meaningful classes. Codes 0..=63 follow ASPRS LAS 1.4 (R15); the bed's parts use the
//! user-definable range 64..=255. Plugins return the same codes (see the plugin ABI).

/// Not classified by any stage yet (ASPRS 0 "created, never classified").
pub const NEVER_CLASSIFIED: u8 = 0;
/// Looked at, but none of the classes below (ASPRS 1 "unclassified").
pub const OTHER: u8 = 1;
/// The ground of the bay (ASPRS 2).
pub const GROUND: u8 = 2;
/// Statistical outlier, dust (ASPRS 7 "low point (noise)", as PDAL's outlier filter).
pub const NOISE: u8 = 7;
/// The floor of the cargo bed.
pub const BED_FLOOR: u8 = 64;
/// Inner face of the front board (toward the cab).
pub const WALL_FRONT: u8 = 65;
/// Inner face of the rear board (tailgate).
pub const WALL_REAR: u8 = 66;
/// Inner face of the left board.
pub const WALL_LEFT: u8 = 67;
/// Inner face of the right board.
pub const WALL_RIGHT: u8 = 68;
/// The truck's cab.
pub const CAB: u8 = 69;

/// Every label a segmenter may output, with its name (for reports and LAS docs).
pub const BED_LABELS: &[(u8, &str)] = &[
    (NEVER_CLASSIFIED, "never classified"),
    (OTHER, "other"),
    (GROUND, "ground"),
    (NOISE, "noise"),
    (BED_FLOOR, "bed floor"),
    (WALL_FRONT, "front wall"),
    (WALL_REAR, "rear wall"),
    (WALL_LEFT, "left wall"),
    (WALL_RIGHT, "right wall"),
    (CAB, "cab"),
];

/// The name of a label, or `None` for a code outside the label set.
pub fn name(label: u8) -> Option<&'static str> {
    BED_LABELS
        .iter()
        .find(|(code, _)| *code == label)
        .map(|(_, n)| *n)
}
