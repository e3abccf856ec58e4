//! Regression test for #5: a chunk index whose offset + length overflows u64 (found by the
//! cargo-fuzz target in its first minute) made the reader panic with an arithmetic overflow
//! instead of reporting a damaged file.

use std::path::Path;

#[test]
fn a_chunk_index_past_the_end_of_u64_is_a_corrupt_file_error() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/issue_5_chunk_offset_overflow.mcap");
    let outcome = std::panic::catch_unwind(|| match clfd_data::DemoFile::open(&path) {
        Ok(demo) => demo.verify().err().map(|e| e.to_string()),
        Err(e) => Some(e.to_string()),
    });
    let error = outcome
        .expect("the reader panicked")
        .expect("the damage went unnoticed");
    assert!(
        error.contains("issue_5_chunk_offset_overflow.mcap"),
        "{error}"
    );
}
