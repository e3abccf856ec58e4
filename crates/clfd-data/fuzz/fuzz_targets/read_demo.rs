//! Bytes in, an error or frames out, never a panic: `DemoFile::open`, then every read.
//!
//!     cd crates/clfd-data/fuzz && cargo +nightly fuzz run read_demo -- -max_total_time=300
//!
//! Seed the corpus with real demo files (`cp ../../../data/demo/demo_0000*.mcap corpus/read_demo/`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    // The reader memory-maps files, so each input goes through a file in memory-backed /dev/shm.
    let path = std::path::PathBuf::from(format!("/dev/shm/clfd-fuzz-{}.mcap", std::process::id()));
    if std::fs::write(&path, bytes).is_err() {
        return;
    }
    if let Ok(demo) = clfd_data::DemoFile::open(&path) {
        let _ = demo.verify();
        for camera in demo.metadata().cameras.clone() {
            let _ = demo.read_image(0, &camera);
        }
    }
});
