//! Regression test for #18: `clfd-gen-demos` and `clfd gen-demos` made data with different
//! robots without saying so, and took `--check` in different forms.

use std::path::Path;
use std::process::Command;

fn gen_demos(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_clfd-gen-demos"))
        .args(args)
        .env("SOURCE_DATE_EPOCH", "1797292800")
        .env_remove("CLFD_PANDA_URDF")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn the_manifest_records_the_robot_the_scene_and_the_time_origin_and_both_check_forms_work() {
    let dir = std::env::temp_dir().join(format!("clfd-issue18-gen-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let flags = [
        "--out",
        d,
        "--demos",
        "1",
        "--res",
        "8",
        "--cameras",
        "front",
        "--jobs",
        "1",
        "--splits",
        "1/0/0",
        "--robot-urdf",
        "bundled",
    ];
    let (ok, text) = gen_demos(&flags);
    assert!(ok, "{text}");
    assert!(
        text.contains("robot: panda_lowpoly (bundled low-poly Panda; asked for the bundled one)"),
        "{text}"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let bundled = clfd_sim::robot_info(None).unwrap();
    assert_eq!(manifest["robot"]["urdf"], serde_json::Value::Null);
    assert_eq!(
        manifest["robot"]["urdf_sha256"],
        bundled.urdf_sha256.as_str()
    );
    assert_eq!(manifest["robot"]["name"], bundled.name.as_str());
    assert_eq!(manifest["time_origin_ns"], 1_797_292_800_000_000_000u64);
    let scene: clfd_sim::SceneConfig = serde_json::from_value(manifest["scene"].clone()).unwrap();
    assert_eq!(scene, clfd_sim::SceneConfig::default());

    let (ok_a, a) = gen_demos(&["--check", d]);
    let (ok_b, b) = gen_demos(&["--out", d, "--check"]);
    assert!(ok_a && ok_b, "{a}\n{b}");
    assert_eq!(a, b);
    assert_eq!(a, format!("{d}: 1 demo files, 0 problem(s)\n"));

    // Another robot into the same data set is refused, naming the robot.
    let urdf = dir.join("copy.urdf");
    std::fs::write(
        &urdf,
        clfd_sim::bundled_panda_urdf().replace("<robot", "<!-- x --><robot"),
    )
    .unwrap();
    let mut other = flags.to_vec();
    let last = other.len() - 1;
    other[last] = urdf.to_str().unwrap();
    let (ok, text) = gen_demos(&other);
    assert!(
        !ok && text.contains("other settings (robot: ") && text.contains("copy.urdf"),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn auto_takes_the_config_then_example_robot_data_then_the_bundled_panda() {
    let dir = std::env::temp_dir().join(format!("clfd-issue18-resolve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let site = dir.join("site-packages");
    let erd = site.join(clfd_sim::EXAMPLE_ROBOT_DATA_PANDA);
    std::fs::create_dir_all(erd.parent().unwrap()).unwrap();
    std::fs::write(&erd, "<robot name='x'/>").unwrap();
    let mut config = clfd_sim::RobotConfig::default();
    let search = [dir.join("empty"), site.clone()];
    // (CLFD_PANDA_URDF is not set in `cargo test`; the Python tests cover it.)
    if std::env::var_os("CLFD_PANDA_URDF").is_none() {
        assert_eq!(
            clfd_sim::resolve_robot_urdf(Some("auto"), &config, &search),
            Some(erd.clone())
        );
        assert_eq!(clfd_sim::resolve_robot_urdf(None, &config, &[]), None);
    }
    assert_eq!(
        clfd_sim::resolve_robot_urdf(Some("bundled"), &config, &search),
        None
    );
    config.urdf = Some("/my/robot.urdf".into());
    assert_eq!(
        clfd_sim::resolve_robot_urdf(Some("auto"), &config, &search).as_deref(),
        Some(Path::new("/my/robot.urdf"))
    );
    assert_eq!(
        clfd_sim::resolve_robot_urdf(Some("/other.urdf"), &config, &search).as_deref(),
        Some(Path::new("/other.urdf"))
    );
    let _ = std::fs::remove_dir_all(&dir);
}
