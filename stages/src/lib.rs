//! bedscan's built-in stages, one file per stage. To add a stage: write `src/<name>.rs` with
//! its config struct, docs, `Stage` impl and tests, then add one line to
//! [`register_builtin`].

use bedscan_pipeline::Registry;

pub mod crop;
pub mod ransac_planes;
pub mod sor;

/// Registers every built-in stage (one line each, sorted by type name).
pub fn register_builtin(registry: &mut Registry) {
    registry.register::<crop::Crop>();
    registry.register::<ransac_planes::RansacPlanes>();
    registry.register::<sor::Sor>();
}

/// A registry with every built-in stage.
pub fn builtin_registry() -> Registry {
    let mut registry = Registry::new();
    register_builtin(&mut registry);
    registry
}
