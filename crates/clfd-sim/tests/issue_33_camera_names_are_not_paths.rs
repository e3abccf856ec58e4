//! Regression test for #33: `clfd gen-demos --config` accepted a camera named
//! `x/../../../ESCAPED` (and names with newlines or `$(...)`), which `clfd export-lerobot` then
//! turned into a folder outside its `--out`. The scene config now refuses such names.

use clfd_sim::SceneConfig;

#[test]
fn a_scene_config_refuses_camera_names_that_are_not_safe() {
    for name in [
        "x/../../../ESCAPED",
        "a\nb",
        "$(touch x)",
        "..",
        ".hidden",
        "",
    ] {
        let mut config = SceneConfig::default();
        config.cameras[0].name = name.into();
        let error = config.validate().expect_err(name).to_string();
        assert!(error.contains("not a safe name"), "{name:?}: {error}");
    }
    let mut config = SceneConfig::default();
    config.cameras[0].name = "wrist_cam-2.left".into();
    config.validate().expect("a safe name passes");
}
