//! A minimal bedscan segmenter plugin: points near the ground plane z = `ground_z` are
//! ground, points above `noise_above_m` are noise, everything else is "other".
#![deny(unsafe_code)]

use bedscan_plugin::{label, CloudView, Error, Frame, Output, Segmenter};
use serde::Deserialize;

/// The stage's options (everything in the pipeline stage except `type`, `path`, `name`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Height of the ground in W (metres).
    #[serde(default)]
    ground_z: f32,
    /// Points within this distance of the ground are ground (metres).
    tolerance_m: f32,
    /// Points higher than this above the ground are noise (metres).
    noise_above_m: f32,
}

pub struct Minimal {
    config: Config,
}

impl Segmenter for Minimal {
    type Config = Config;

    fn new(config: Config) -> Result<Self, Error> {
        if config.tolerance_m.is_nan() || config.tolerance_m <= 0.0 {
            return Err("option `tolerance_m`: must be positive".into());
        }
        Ok(Minimal { config })
    }

    fn segment(&mut self, cloud: &CloudView<'_>) -> Result<Output, Error> {
        if cloud.frame != Frame::World {
            return Err(format!("needs a cloud in frame W, got {:?}", cloud.frame).into());
        }
        let c = &self.config;
        let labels = cloud
            .z
            .iter()
            .map(|&z| {
                let height = z - c.ground_z;
                if height.abs() <= c.tolerance_m {
                    label::GROUND
                } else if height > c.noise_above_m {
                    label::NOISE
                } else {
                    label::OTHER
                }
            })
            .collect();
        Ok(Output::labels(labels))
    }
}

bedscan_plugin::export_segmenter!(Minimal, name = "minimal", description = "ground by height");
