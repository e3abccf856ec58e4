//! Regression test for #19 (seen in CI): two generators starting on one directory both wrote
//! `manifest.json.partial` and renamed it; the slower one's rename found the file gone and
//! failed with "No such file or directory", and the faster one's time origin could be
//! overwritten by the other's. Now exactly one writer creates the manifest and every other
//! one reads and compares it.

use std::sync::Barrier;

use clfd_data::{DemoStore, ImageEncoding, Manifest};

#[test]
fn writers_starting_together_all_get_the_one_manifest() {
    for attempt in 0..20 {
        let dir = std::env::temp_dir().join(format!(
            "clfd-manifest-race-{}-{attempt}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        let writers = 8;
        let start = Barrier::new(writers);
        let origins: Vec<u64> = std::thread::scope(|scope| {
            let runs: Vec<_> = (0..writers as u64)
                .map(|n| {
                    let (dir, start) = (&dir, &start);
                    scope.spawn(move || {
                        let mut manifest = Manifest::new(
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
                        manifest.time_origin_ns = 1_000 + n;
                        start.wait();
                        DemoStore::create(dir, &manifest).map(|m| m.time_origin_ns)
                    })
                })
                .collect();
            runs.into_iter()
                .map(|run| run.join().unwrap().expect("every writer succeeds"))
                .collect()
        });
        let on_disk = DemoStore::read_manifest(&dir).unwrap().time_origin_ns;
        assert!(
            origins.iter().all(|&o| o == on_disk),
            "attempt {attempt}: writers saw {origins:?}, the file holds {on_disk}"
        );
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|name| name != "manifest.json")
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
