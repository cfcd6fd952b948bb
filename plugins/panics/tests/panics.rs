//! A panic in a Rust plugin is caught by the SDK and reaches the host as an error; the host
//! process goes on, and the instance that panicked refuses further work.

use bedscan_pipeline::plugin_host::{self, PluginError};
use bedscan_pipeline::{Frame, PointCloud};
use serde_json::json;

fn plugin() -> std::sync::Arc<plugin_host::Plugin> {
    let path = bedscan_plugin::testing::workspace_cdylib("bedscan_panics").unwrap();
    plugin_host::load(&path).unwrap()
}

fn cloud() -> PointCloud {
    PointCloud::from_xyz(Frame::World, vec![0.0; 4], vec![1.0; 4], vec![2.0; 4])
}

#[test]
fn a_panic_in_create_is_a_create_error() {
    let err = plugin().create(&json!({"panic_in": "create"})).unwrap_err();
    assert!(matches!(err, PluginError::Create { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("panicked: deliberate panic in create"),
        "{text}"
    );
    assert!(text.contains("libbedscan_panics"), "{text}");
}

#[test]
fn a_panic_in_segment_is_a_segment_error_and_poisons_the_instance() {
    let plugin = plugin();
    let instance = plugin.create(&json!({"panic_in": "segment"})).unwrap();
    let err = instance.segment(&cloud(), None).unwrap_err();
    assert!(matches!(err, PluginError::Segment { .. }), "{err}");
    assert!(err.to_string().contains("index out of bounds"), "{err}");
    let again = instance.segment(&cloud(), None).unwrap_err();
    assert!(again.to_string().contains("panicked earlier"), "{again}");
    // Other instances of the same plugin are unaffected.
    let fine = plugin.create(&json!({"panic_in": "never"})).unwrap();
    assert_eq!(fine.segment(&cloud(), None).unwrap().labels, vec![1; 4]);
}

#[test]
fn option_errors_from_the_sdk_name_the_option() {
    let err = plugin()
        .create(&json!({"panic_in": "never", "typo": 1}))
        .unwrap_err();
    assert!(err.to_string().contains("unknown field `typo`"), "{err}");
    let err = plugin()
        .create(&json!({"panic_in": "sometimes"}))
        .unwrap_err();
    assert!(err.to_string().contains("option `panic_in`"), "{err}");
}
