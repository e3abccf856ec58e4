//! Regression test for #28 (seen rerunning `clfd reproduce --profile standard`): random
//! cameras added `random_cameras` (count 0 by default) to the scene config every manifest
//! records, so a data set made before them compared as "scene config differs" and could never
//! be resumed or reused. No random camera is the same scene whether recorded or not; a real
//! count still differs.

use clfd_data::{DemoStore, ImageEncoding, Manifest};

fn manifest(scene: serde_json::Value) -> Manifest {
    let mut m = Manifest::new(
        vec!["front".into()],
        8,
        6,
        ImageEncoding::Raw,
        20.0,
        2,
        [1, 1, 0],
        0,
        "clfd-sim",
    );
    m.scene = Some(scene);
    m
}

#[test]
fn a_scene_recorded_before_random_cameras_resumes_with_none_and_refuses_some() {
    let dir = std::env::temp_dir().join(format!("clfd-issue-28-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let before = serde_json::json!({"physics": {"dt": 0.05}});
    DemoStore::create(&dir, &manifest(before)).unwrap();
    let none = serde_json::json!({"physics": {"dt": 0.05}, "random_cameras": {"count": 0}});
    let kept = DemoStore::create(&dir, &manifest(none.clone())).unwrap();
    assert!(
        kept.scene.unwrap().get("random_cameras").is_none(),
        "the manifest is kept"
    );
    let some = serde_json::json!({"physics": {"dt": 0.05}, "random_cameras": {"count": 2}});
    let error = DemoStore::create(&dir, &manifest(some))
        .unwrap_err()
        .to_string();
    assert!(error.contains("scene config differs"), "{error}");

    // And the other way round: a data set that records none resumes without the key.
    let _ = std::fs::remove_dir_all(&dir);
    DemoStore::create(&dir, &manifest(none)).unwrap();
    DemoStore::create(
        &dir,
        &manifest(serde_json::json!({"physics": {"dt": 0.05}})),
    )
    .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
