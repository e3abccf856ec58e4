//! Regression tests for #5, both found by the cargo-fuzz target: index offsets whose
//! offset + length overflows u64 made the reader panic instead of reporting a damaged file;
//! first a chunk index (in our code), then a metadata index (inside the mcap crate, which
//! trusts the offsets it is given).

use std::path::Path;

fn assert_reported_not_panicked(name: &str) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    let outcome = std::panic::catch_unwind(|| match clfd_data::DemoFile::open(&path) {
        Ok(demo) => demo.verify().err().map(|e| e.to_string()),
        Err(e) => Some(e.to_string()),
    });
    let error = outcome
        .expect("the reader panicked")
        .expect("the damage went unnoticed");
    assert!(error.contains(name), "{error}");
}

#[test]
fn a_chunk_index_past_the_end_of_u64_is_a_corrupt_file_error() {
    assert_reported_not_panicked("issue_5_chunk_offset_overflow.mcap");
}

#[test]
fn a_metadata_index_past_the_end_of_u64_is_a_corrupt_file_error() {
    assert_reported_not_panicked("issue_5_metadata_offset_overflow.mcap");
}
