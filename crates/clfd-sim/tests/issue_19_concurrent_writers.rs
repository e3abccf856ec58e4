//! Two generators on one `--out` corrupted it silently: each deleted every `*.mcap.partial`
//! at start, so one run could rename or lose the other's half-written file, and shards sharing
//! a directory (what `--shard` is for) died on their own partial files. Now each writer has its
//! own partial name and holds a lock per demo, and only the holder removes a demo's leftovers.

use std::path::PathBuf;

use clfd_data::DemoStore;
use clfd_sim::{generate, GenerateOptions};

fn options(out: &std::path::Path, shard: (usize, usize)) -> GenerateOptions {
    // Before any renderer (generate makes them): Mesa complains without a runtime directory.
    static RUNTIME_DIR: std::sync::Once = std::sync::Once::new();
    RUNTIME_DIR.call_once(clfd_sim::ensure_runtime_dir);
    GenerateOptions {
        out: out.into(),
        demos: 6,
        resolution: 16,
        cameras: vec!["front".into()],
        jobs: 1,
        shard,
        splits: [4, 1, 1],
        progress: false,
        ..Default::default()
    }
}

fn fresh(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clfd-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn shards_and_duplicate_runs_share_one_directory_without_losing_a_demo() {
    for (name, shards) in [("shards", [(0, 2), (1, 2)]), ("twice", [(0, 1), (0, 1)])] {
        let out = fresh(name);
        let reports = std::thread::scope(|scope| {
            let runs = shards.map(|shard| {
                let options = options(&out, shard);
                scope.spawn(move || generate(&options))
            });
            runs.map(|run| run.join().expect("no panic").expect("generation succeeds"))
        });
        let written: usize = reports.iter().map(|r| r.written).sum();
        assert_eq!(written, 6, "{name}: every demo written once ({reports:?})");
        let problems = DemoStore::verify(&out);
        assert!(problems.is_empty(), "{name}: {problems:?}");
        assert_eq!(DemoStore::open(&out).unwrap().demos().len(), 6, "{name}");
        assert_eq!(
            lock_files(&out),
            Vec::<String>::new(),
            "{name}: locks left behind"
        );
    }
}

fn lock_files(out: &std::path::Path) -> Vec<String> {
    let names = std::fs::read_dir(out).unwrap().flatten();
    let names = names.map(|entry| entry.file_name().to_string_lossy().into_owned());
    names.filter(|name| name.ends_with(".lock")).collect()
}

#[test]
fn leftovers_of_a_killed_writer_go_and_a_live_writer_s_file_stays() {
    let out = fresh("leftover");
    let run = || {
        generate(&GenerateOptions {
            demos: 3,
            ..options(&out, (0, 1))
        })
        .unwrap()
    };
    run();
    std::fs::remove_file(DemoStore::demo_path(&out, 2)).unwrap();
    // A live writer of demo 2 (it holds the demo's lock): its partial file is left alone.
    let live = out.join("demo_00002.mcap.999999-0.partial");
    std::fs::write(&live, b"being written").unwrap();
    let lock = std::fs::File::create(out.join("demo_00002.mcap.lock")).unwrap();
    lock.try_lock().unwrap();
    let report = run();
    assert_eq!((report.written, report.skipped), (0, 3));
    assert!(live.exists(), "another writer's file was deleted");
    // That writer was killed: the lock goes with it, and the next run cleans up and writes.
    drop(lock);
    let report = run();
    assert_eq!((report.written, report.skipped), (1, 2));
    assert!(!live.exists());
    assert!(DemoStore::verify(&out).is_empty());
    assert_eq!(lock_files(&out), Vec::<String>::new());
}
