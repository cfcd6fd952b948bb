//! bedscan's built-in stages, one file per stage. To add a stage: write `src/<name>.rs` with
//! its config struct, docs, `Stage` impl and tests, then add one line to
//! [`register_builtin`].

use bedscan_pipeline::Registry;

pub mod bed_corners;
pub mod bed_fit;
#[cfg(test)]
pub(crate) mod bed_scene_test;
pub mod calibrate_321;
pub mod crop;
pub mod decode_sick;
pub mod deskew;
pub mod dust_filter;
pub mod ground_check;
pub mod plugin;
pub mod ransac_planes;
pub mod read_las;
pub mod segment_bed;
pub mod sor;
pub mod transform;

/// Registers every built-in stage (one line each, sorted by type name).
pub fn register_builtin(registry: &mut Registry) {
    registry.register::<bed_corners::BedCorners>();
    registry.register::<calibrate_321::Calibrate321>();
    registry.register::<crop::Crop>();
    registry.register::<decode_sick::DecodeSick>();
    registry.register::<deskew::Deskew>();
    registry.register::<dust_filter::DustFilter>();
    registry.register::<ground_check::GroundCheck>();
    registry.register::<plugin::PluginStage>();
    registry.register::<ransac_planes::RansacPlanes>();
    registry.register::<read_las::ReadLas>();
    registry.register::<segment_bed::SegmentBed>();
    registry.register::<sor::Sor>();
    registry.register::<transform::Transform>();
}

/// A registry with every built-in stage.
pub fn builtin_registry() -> Registry {
    let mut registry = Registry::new();
    register_builtin(&mut registry);
    registry
}
