//! bedscan-sim: a SICK LMS1xx on a rotating platform over a static scene, with exact ground
//! truth. It is the referee for accuracy, the demo's data source and the way to test a
//! segmenter.
//!
//! - [`Scene`]: the scene file (`pipelines/scenes/*.yaml`), or built in code.
//! - [`simulate`]: one sweep in memory ([`Simulation`]: capture bytes, encoder.csv text,
//!   [`Truth`], per-beam truth); [`Simulation::write_dir`] writes it out.
//!
//! Every formula follows `docs/frames.md`: beam direction d_L(theta) =
//! (0, cos theta, sin theta), p_R = Rz(alpha) (p_L + (r, 0, 0)), p_W = world_from_rotation p_R,
//! beam time t_i = t_scan + time_offset + i dt.

pub mod error;
pub mod footprint;
pub mod scene;
pub mod shape;
pub mod simulate;
pub mod truck;
pub mod truth;
pub mod world;

pub use error::SimError;
pub use scene::{Mode, Object, Scene};
pub use simulate::{simulate, BeamTruth, Simulation};
pub use truck::{Truck, TruckDims, TruckKind};
pub use truth::Truth;
