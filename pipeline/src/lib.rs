//! bedscan engine: the point cloud, the stage interface, the data that flows between
//! stages, shared geometry, and (in later modules) YAML pipelines, DAG execution, LAS I/O
//! and the plugin host.

pub mod atomic;
pub mod calibration;
pub mod cloud;
pub mod data;
pub mod error;
pub mod geom;
pub mod labels;
pub mod measurement;
pub mod plugin_host;
pub mod registry;
pub mod scans;
pub mod stage;

pub use cloud::{Frame, PointCloud};
pub use data::{Input, InputPort, Need, Output, PortType, Ports};
pub use error::StageError;
pub use registry::Registry;
pub use scans::{ScanInfo, ScanTable};
pub use stage::{BuildContext, RunContext, Stage};
