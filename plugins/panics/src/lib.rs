//! A segmenter that panics on purpose (`panic_in: create | segment`), or labels everything
//! `other`. The host's tests load it to prove a panic in a Rust plugin becomes an error.
#![deny(unsafe_code)]

use bedscan_plugin::{label, CloudView, Error, Output, Segmenter};
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Where to panic: "create", "segment" or "never".
    panic_in: String,
}

pub struct Panics {
    panic_in_segment: bool,
}

impl Segmenter for Panics {
    type Config = Config;

    fn new(config: Config) -> Result<Self, Error> {
        match config.panic_in.as_str() {
            "create" => panic!("deliberate panic in create"),
            "segment" => Ok(Panics {
                panic_in_segment: true,
            }),
            "never" => Ok(Panics {
                panic_in_segment: false,
            }),
            other => {
                Err(format!("option `panic_in`: `{other}` is not create, segment or never").into())
            }
        }
    }

    fn segment(&mut self, cloud: &CloudView<'_>) -> Result<Output, Error> {
        if self.panic_in_segment {
            let empty: Vec<u8> = vec![];
            // An index out of bounds, like a real bug would.
            let _ = empty[cloud.len()];
        }
        Ok(Output::labels(vec![label::OTHER; cloud.len()]))
    }
}

bedscan_plugin::export_segmenter!(
    Panics,
    name = "panics",
    description = "panics on purpose (tests)"
);
