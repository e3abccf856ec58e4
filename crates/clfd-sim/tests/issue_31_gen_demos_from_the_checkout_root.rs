//! Regression test for #31: `clfd-gen-demos --robot-urdf auto` run from the checkout root found
//! the real Panda under `./.venv` as a relative path, and its meshes were then looked up from
//! `/`: "mesh (collision of link panda_link0) cannot be used: no collider could be built".

use std::path::{Path, PathBuf};
use std::process::Command;

fn checkout_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn auto_from_the_checkout_root_finds_the_real_panda_with_an_absolute_path() {
    let root = checkout_root();
    let found = std::fs::read_dir(root.join(".venv/lib"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path().join("site-packages"))
        .any(|site| site.join(clfd_sim::EXAMPLE_ROBOT_DATA_PANDA).is_file());
    if !found {
        // `make test` builds ./.venv with example-robot-data before cargo test runs.
        eprintln!(
            "skipped: no ./.venv with example-robot-data in {}",
            root.display()
        );
        return;
    }
    let out = std::env::temp_dir().join(format!("clfd-issue31-root-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let run = Command::new(env!("CARGO_BIN_EXE_clfd-gen-demos"))
        .current_dir(&root)
        .args(["--out", out.to_str().unwrap(), "--demos", "1", "--res", "8"])
        .args(["--cameras", "front", "--jobs", "1", "--splits", "1/0/0"])
        .env_remove("CLFD_PANDA_URDF")
        .env_remove("VIRTUAL_ENV")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&run.stdout).into_owned() + &String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{text}");
    let line = text.lines().find(|l| l.starts_with("robot: ")).unwrap();
    assert!(
        line.starts_with("robot: panda (/") && line.contains("auto: example-robot-data in /"),
        "{line}"
    );
    let _ = std::fs::remove_dir_all(&out);
}
