//! Regression tests for #33: a data set someone sent you is input its maker shaped. A camera
//! named `x/../../../ESCAPED` made an export write outside its folder; a manifest planning
//! 10^9 demos took `--check` 7.8 GB and 176 s and 10^15 aborted the process on an allocation;
//! `control_hz` 0 divided by zero downstream; a manifest that is a link to `/dev/zero` was read
//! until memory ran out, and a FIFO blocked the open forever. Each is now refused by name.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use clfd_data::{DemoStore, ImageEncoding, Manifest};

fn data_set(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clfd-issue-33-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let manifest = Manifest::new(
        vec!["front".into(), "top".into()],
        8,
        8,
        ImageEncoding::Raw,
        20.0,
        4,
        [2, 1, 1],
        0,
        "clfd-sim",
    );
    DemoStore::create(&dir, &manifest).unwrap();
    dir
}

/// Rewrites one field of the data set's manifest.json (raw JSON text).
fn craft(dir: &Path, field: &str, value: &str) {
    let path = dir.join("manifest.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    json[field] = serde_json::from_str(value).unwrap();
    std::fs::write(&path, serde_json::to_string(&json).unwrap()).unwrap();
}

fn refused_quickly(dir: &Path) -> String {
    let started = Instant::now();
    let error = DemoStore::read_manifest(dir).expect_err("the crafted manifest is refused");
    let problems = DemoStore::verify(dir);
    assert!(!problems.is_empty(), "verify found nothing wrong");
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "took {:?}",
        started.elapsed()
    );
    error.to_string()
}

#[test]
fn crafted_camera_names_rates_and_counts_are_refused_by_name() {
    for (field, value, says) in [
        (
            "cameras",
            r#"["front", "x/../../../ESCAPED"]"#,
            "not a safe name",
        ),
        ("cameras", r#"["front", "a\nb"]"#, "not a safe name"),
        ("cameras", r#"["front", "$(touch x)"]"#, "not a safe name"),
        ("cameras", r#"["front", ".."]"#, "not a safe name"),
        ("control_hz", "0", "control_hz 0"),
        ("control_hz", "1e39", "control_hz"),
        ("control_hz", "-20", "control_hz -20"),
        ("demos", "1000000000", "at most 1000000"),
        ("demos", "1000000000000000", "at most 1000000"),
    ] {
        let dir = data_set(&format!("{field}-{}", value.len()));
        craft(&dir, field, value);
        let error = refused_quickly(&dir);
        assert!(error.contains(says), "{field} = {value}: {error}");
        assert!(error.contains("manifest.json"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn a_manifest_that_is_a_device_or_a_fifo_is_refused_without_reading() {
    let dir = data_set("zero");
    std::fs::remove_file(dir.join("manifest.json")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.join("manifest.json")).unwrap();
    assert!(refused_quickly(&dir).contains("not a regular file"));
    std::fs::remove_file(dir.join("manifest.json")).unwrap();
    let made = std::process::Command::new("mkfifo")
        .arg(dir.join("manifest.json"))
        .status()
        .unwrap();
    assert!(made.success());
    assert!(refused_quickly(&dir).contains("not a regular file"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_data_set_cannot_be_created_with_a_camera_that_is_a_path() {
    let manifest = Manifest::new(
        vec!["../outside".into()],
        8,
        8,
        ImageEncoding::Raw,
        20.0,
        1,
        [1, 0, 0],
        0,
        "clfd-sim",
    );
    let dir = std::env::temp_dir().join(format!("clfd-issue-33-{}-create", std::process::id()));
    let error = DemoStore::create(&dir, &manifest).unwrap_err().to_string();
    assert!(error.contains("not a safe name"), "{error}");
}
