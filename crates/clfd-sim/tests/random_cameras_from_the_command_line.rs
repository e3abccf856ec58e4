//! `clfd-gen-demos --random-cameras K` (#28): K cameras at viewpoints drawn per demo, recorded
//! with the fixed ones; the flag wins over the config's count, wherever it stands.

use std::process::Command;

fn manifest_of(dir: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let _ = std::fs::remove_dir_all(dir);
    let mut args = vec!["--out", dir.to_str().unwrap(), "--demos", "1", "--res", "8"];
    args.extend([
        "--jobs",
        "1",
        "--splits",
        "1/0/0",
        "--robot-urdf",
        "bundled",
    ]);
    args.extend(extra);
    let out = Command::new(env!("CARGO_BIN_EXE_clfd-gen-demos"))
        .args(&args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn random_cameras_are_recorded_and_the_flag_wins_over_the_config() {
    let dir = std::env::temp_dir().join(format!("clfd-random-cameras-{}", std::process::id()));
    let manifest = manifest_of(&dir, &["--random-cameras", "2"]);
    let cameras: Vec<&str> = manifest["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    assert_eq!(
        cameras,
        ["wrist", "front", "top", "overhead", "right", "random0", "random1"]
    );
    assert_eq!(manifest["scene"]["random_cameras"]["count"], 2);

    let config = std::env::temp_dir().join(format!("clfd-random-{}.toml", std::process::id()));
    std::fs::write(
        &config,
        "[random_cameras]\ncount = 5\nfov_y_deg = [30.0, 35.0]\n",
    )
    .unwrap();
    let path = config.to_str().unwrap();
    let manifest = manifest_of(&dir, &["--random-cameras", "1", "--config", path]);
    assert_eq!(manifest["scene"]["random_cameras"]["count"], 1);
    assert_eq!(manifest["scene"]["random_cameras"]["fov_y_deg"][1], 35.0);
    assert_eq!(manifest["cameras"].as_array().unwrap().len(), 6);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&config);
}
