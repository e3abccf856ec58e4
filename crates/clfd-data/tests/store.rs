//! The store on synthetic frames: round trip, bad files, missing cameras and steps.

use std::path::PathBuf;

use clfd_data::writer_support::robot_record;
use clfd_data::{
    DataError, DemoFile, DemoMetadata, DemoStore, DemoWriter, ImageEncoding, Manifest, StepRecord,
    TaskState,
};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clfd-data-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

const W: u32 = 16;
const H: u32 = 12;

fn frame(step: usize, camera: usize) -> Vec<u8> {
    (0..(W * H * 3) as usize)
        .map(|i| ((i * 7 + step * 13 + camera * 101) % 251) as u8)
        .collect()
}

fn cameras() -> Vec<String> {
    vec!["front".into(), "wrist".into()]
}

fn write_demo(
    dir: &std::path::Path,
    index: usize,
    steps: usize,
    encoding: ImageEncoding,
) -> PathBuf {
    write_demo_with(dir, index, steps, encoding, robot_record)
}

fn write_demo_with(
    dir: &std::path::Path,
    index: usize,
    steps: usize,
    encoding: ImageEncoding,
    record: impl Fn(usize) -> clfd_data::RobotRecord,
) -> PathBuf {
    let path = DemoStore::demo_path(dir, index);
    let mut writer = DemoWriter::create(&path, &cameras(), W, H, encoding, true).unwrap();
    for step in 0..steps {
        let images = [frame(step, 0), frame(step, 1)];
        let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        writer
            .write_step(&StepRecord {
                step: step as u32,
                time_ns: step as u64 * 50_000_000,
                images: &refs,
                robot: Some(record(step)),
                frames: &[],
            })
            .unwrap();
    }
    writer
        .finish(&DemoMetadata {
            format_version: clfd_data::FORMAT_VERSION,
            index,
            seed: 100 + index as u64,
            split: "train".into(),
            success: true,
            cameras: cameras(),
            width: W,
            height: H,
            image_encoding: encoding,
            steps,
            stage_boundary: Some(steps / 2),
            control_hz: 20.0,
            has_robot_state: true,
            software: "test".into(),
            time_origin_ns: 0,
        })
        .unwrap()
}

#[test]
fn what_is_written_is_read_bit_for_bit_raw_and_png() {
    for encoding in [ImageEncoding::Raw, ImageEncoding::Png] {
        let dir = temp_dir(&format!("roundtrip-{encoding:?}"));
        let path = write_demo(&dir, 0, 30, encoding);
        let demo = DemoFile::open(&path).unwrap();
        assert_eq!(demo.steps(), 30);
        for step in [0, 1, 17, 29] {
            for (c, camera) in cameras().iter().enumerate() {
                assert_eq!(
                    demo.read_image(step, camera).unwrap(),
                    frame(step, c),
                    "{encoding:?} step {step} {camera}"
                );
            }
        }
        let states = demo.states().unwrap();
        for step in [0usize, 29] {
            let want = robot_record(step);
            assert_eq!(states.joint_positions[step], want.joint_positions);
            assert_eq!(states.box_position[step], want.box_pose.0);
            assert_eq!(states.stage[step], u8::from(want.task.stage == "place"));
            assert_eq!(
                clfd_data::PHASES[states.phase[step] as usize],
                want.task.phase,
                "step {step}"
            );
        }
        demo.verify().unwrap();
    }
}

#[test]
fn a_data_set_reads_batches_across_demos() {
    let dir = temp_dir("batch");
    let manifest = Manifest::new(
        cameras(),
        W,
        H,
        ImageEncoding::Raw,
        20.0,
        3,
        [1, 1, 1],
        100,
        "test",
    );
    DemoStore::create(&dir, &manifest).unwrap();
    for i in 0..3 {
        write_demo(&dir, i, 10 + i, ImageEncoding::Raw);
    }
    let set = DemoStore::open(&dir).unwrap();
    assert_eq!(set.demos().len(), 3);
    let frames = [(0, 3, "front"), (2, 11, "wrist"), (1, 0, "front")];
    let mut out = vec![0u8; frames.len() * (W * H * 3) as usize];
    set.read_batch(&frames, &mut out).unwrap();
    let n = (W * H * 3) as usize;
    assert_eq!(&out[..n], frame(3, 0).as_slice());
    assert_eq!(&out[n..2 * n], frame(11, 1).as_slice());
    assert!(DemoStore::verify(&dir).is_empty());
}

#[test]
fn a_manifest_with_other_settings_is_refused() {
    let dir = temp_dir("manifest");
    let manifest = Manifest::new(
        cameras(),
        W,
        H,
        ImageEncoding::Raw,
        20.0,
        3,
        [1, 1, 1],
        0,
        "test",
    );
    DemoStore::create(&dir, &manifest).unwrap();
    DemoStore::create(&dir, &manifest).unwrap();
    let other = Manifest::new(
        cameras(),
        W * 2,
        H,
        ImageEncoding::Raw,
        20.0,
        3,
        [1, 1, 1],
        0,
        "test",
    );
    assert!(matches!(
        DemoStore::create(&dir, &other),
        Err(DataError::Manifest { .. })
    ));
}

#[test]
fn missing_camera_and_step_are_clear_errors() {
    let dir = temp_dir("missing");
    let demo = DemoFile::open(&write_demo(&dir, 0, 5, ImageEncoding::Raw)).unwrap();
    let err = demo.read_image(0, "top").unwrap_err();
    assert!(matches!(err, DataError::MissingCamera { .. }), "{err}");
    assert!(err.to_string().contains("front, wrist"), "{err}");
    let err = demo.read_image(5, "front").unwrap_err();
    assert!(
        matches!(
            err,
            DataError::MissingStep {
                step: 5,
                steps: 5,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn truncated_corrupt_and_foreign_files_are_errors_naming_the_file() {
    let dir = temp_dir("corrupt");
    let path = write_demo(&dir, 0, 8, ImageEncoding::Raw);
    let bytes = std::fs::read(&path).unwrap();

    let truncated = dir.join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = DemoFile::open(&truncated).err().unwrap();
    assert!(
        err.to_string().contains("truncated.mcap") && err.to_string().contains("truncated"),
        "{err}"
    );

    let foreign = dir.join("foreign.mcap");
    std::fs::write(&foreign, b"hello, this is not an mcap file at all").unwrap();
    let err = DemoFile::open(&foreign).err().unwrap();
    assert!(err.to_string().contains("not an MCAP file"), "{err}");

    // Flip bytes inside the first chunk's compressed data: decompression or the CRC fails.
    let flipped = dir.join("flipped.mcap");
    let mut damaged = bytes.clone();
    for b in &mut damaged[400..420] {
        *b ^= 0x5a;
    }
    std::fs::write(&flipped, &damaged).unwrap();
    let result = DemoFile::open(&flipped).and_then(|f| f.verify());
    let err = result
        .err()
        .unwrap_or_else(|| panic!("damage was not detected"));
    assert!(err.to_string().contains("flipped.mcap"), "{err}");

    let problems = DemoStore::verify(&dir);
    let bad: Vec<String> = problems
        .iter()
        .map(|(p, _)| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for name in [
        "truncated.mcap",
        "foreign.mcap",
        "flipped.mcap",
        "manifest.json",
    ] {
        assert!(
            bad.iter().any(|b| b == name),
            "{name} not reported: {bad:?}"
        );
    }
    assert!(
        !bad.iter().any(|b| b == "demo_00000.mcap"),
        "a sound file was reported: {bad:?}"
    );
}

#[test]
fn an_unfinished_writer_leaves_no_file_behind() {
    let dir = temp_dir("unfinished");
    let path = DemoStore::demo_path(&dir, 0);
    {
        let mut writer =
            DemoWriter::create(&path, &cameras(), W, H, ImageEncoding::Raw, false).unwrap();
        let images = [frame(0, 0), frame(0, 1)];
        let refs: Vec<&[u8]> = images.iter().map(Vec::as_slice).collect();
        writer
            .write_step(&StepRecord {
                step: 0,
                time_ns: 0,
                images: &refs,
                robot: None,
                frames: &[],
            })
            .unwrap();
    }
    assert!(!path.exists());
    assert!(
        std::fs::read_dir(&dir).unwrap().next().is_none(),
        "a partial file was left"
    );
    assert!(DemoStore::completed(&dir).unwrap().is_empty());
}

#[test]
fn wrong_image_sizes_are_refused_on_write() {
    let dir = temp_dir("sizes");
    let mut writer = DemoWriter::create(
        &DemoStore::demo_path(&dir, 0),
        &cameras(),
        W,
        H,
        ImageEncoding::Raw,
        false,
    )
    .unwrap();
    let small = vec![0u8; 10];
    let refs: Vec<&[u8]> = vec![&small, &small];
    let err = writer
        .write_step(&StepRecord {
            step: 0,
            time_ns: 0,
            images: &refs,
            robot: None,
            frames: &[],
        })
        .unwrap_err();
    assert!(err.to_string().contains("expected 12x16x3"), "{err}");
    let _ = TaskState::default();
}

/// Not cargo-fuzz (that needs a nightly toolchain this machine cannot fetch), but the same
/// contract: arbitrary damage to a demo file gives an error or frames, never a panic.
#[test]
fn randomly_damaged_files_never_panic_the_reader() {
    let dir = temp_dir("damage");
    let good = std::fs::read(write_demo(&dir, 0, 6, ImageEncoding::Raw)).unwrap();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let path = dir.join("damaged.mcap");
    for round in 0..400 {
        let mut bytes = good.clone();
        match round % 3 {
            0 => {
                for _ in 0..1 + next() % 8 {
                    let at = (next() as usize) % bytes.len();
                    bytes[at] = next() as u8;
                }
            }
            1 => bytes.truncate((next() as usize) % bytes.len()),
            _ => {
                let at = (next() as usize) % bytes.len();
                let len = ((next() as usize) % 64).min(bytes.len() - at);
                bytes.drain(at..at + len);
            }
        }
        std::fs::write(&path, &bytes).unwrap();
        let outcome = std::panic::catch_unwind(|| {
            if let Ok(file) = DemoFile::open(&path) {
                let _ = file.verify();
                let _ = file.read_image(0, "front");
            }
        });
        assert!(outcome.is_ok(), "round {round}: the reader panicked");
    }
}

fn manifest_with(width: u32, height: u32, cameras: Vec<String>) -> Manifest {
    Manifest::new(
        cameras,
        width,
        height,
        ImageEncoding::Raw,
        20.0,
        1,
        [1, 0, 0],
        0,
        "test",
    )
}

#[test]
fn issue_19_sizes_from_a_manifest_are_bounded_not_a_panic_or_a_2tb_allocation() {
    for (width, height) in [(0, 16), (16, 0), (65536, 65536)] {
        let dir = temp_dir(&format!("size-{width}x{height}"));
        let good = manifest_with(W, H, cameras());
        DemoStore::create(&dir, &good).unwrap();
        // Edit the file as a user (or damage) would: the reader must refuse it, naming it.
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).unwrap();
        let text = text
            .replace(&format!("\"width\": {W}"), &format!("\"width\": {width}"))
            .replace(
                &format!("\"height\": {H}"),
                &format!("\"height\": {height}"),
            );
        std::fs::write(&path, text).unwrap();
        let message = DemoStore::open(&dir).err().expect("refused").to_string();
        assert!(
            message.contains("manifest.json") && message.contains("each side must be in"),
            "{message}"
        );
        assert!(DemoStore::create(&dir, &manifest_with(width, height, cameras())).is_err());
    }
}

#[test]
fn issue_19_a_camera_listed_twice_is_refused_before_anything_is_written() {
    let dir = temp_dir("twice").join("set");
    let twice = manifest_with(W, H, vec!["front".into(), "front".into()]);
    let error = DemoStore::create(&dir, &twice).unwrap_err().to_string();
    assert!(error.contains("each once"), "{error}");
    assert!(!dir.exists());
}

#[cfg(unix)]
#[test]
fn issue_19_a_fifo_named_like_a_demo_is_an_error_not_a_hang() {
    let dir = temp_dir("fifo");
    DemoStore::create(&dir, &manifest_with(W, H, cameras())).unwrap();
    let fifo = DemoStore::demo_path(&dir, 0);
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let message = DemoStore::open(&dir).err().expect("refused").to_string();
    assert!(message.contains("not a regular file"), "{message}");
}

#[test]
fn issue_19_a_demo_truncated_while_open_is_an_error_not_sigbus() {
    let dir = temp_dir("truncate-open");
    let path = write_demo(&dir, 0, 40, ImageEncoding::Raw);
    let demo = DemoFile::open(&path).unwrap();
    let length = std::fs::metadata(&path).unwrap().len();
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(length / 3).unwrap();
    let message = demo.read_image(39, "front").unwrap_err().to_string();
    assert!(message.contains("truncated"), "{message}");
}

fn three_demo_set(name: &str) -> PathBuf {
    let dir = temp_dir(name);
    let manifest = Manifest {
        demos: 3,
        splits: [1, 1, 1],
        ..manifest_with(W, H, cameras())
    };
    DemoStore::create(&dir, &manifest).unwrap();
    for i in 0..3 {
        write_demo(&dir, i, 12, ImageEncoding::Raw);
    }
    assert!(DemoStore::verify(&dir).is_empty());
    dir
}

fn problems(dir: &std::path::Path) -> String {
    DemoStore::verify(dir)
        .iter()
        .map(|(p, e)| format!("{}: {e}\n", p.display()))
        .collect()
}

#[test]
fn issue_19_verify_missed_a_flipped_bit_in_a_message_index() {
    let dir = three_demo_set("index-bit");
    let path = DemoStore::demo_path(&dir, 1);
    let mut bytes = std::fs::read(&path).unwrap();
    // A message index record: opcode, length, channel id, records length, then (log time,
    // offset) pairs. Flip a bit of the first log time.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let index = &summary.chunk_indexes[0];
    let at = *index.message_index_offsets.values().next().unwrap() as usize;
    bytes[at + 1 + 8 + 2 + 4 + 1] ^= 0x01;
    std::fs::write(&path, bytes).unwrap();
    let report = problems(&dir);
    assert!(report.contains("data section CRC mismatch"), "{report}");
}

#[test]
fn issue_19_verify_reports_foreign_demos_stray_names_leftovers_and_missing_demos() {
    let dir = three_demo_set("foreign");
    // A demo of another data set (another resolution) copied in place of demo 2.
    let other = temp_dir("foreign-other");
    let path = other.join("demo_00002.mcap");
    let mut writer =
        DemoWriter::create(&path, &cameras(), W * 2, H, ImageEncoding::Raw, false).unwrap();
    let image = vec![0u8; (W * 2 * H * 3) as usize];
    writer
        .write_step(&StepRecord {
            step: 0,
            time_ns: 0,
            images: &[&image, &image],
            robot: None,
            frames: &[],
        })
        .unwrap();
    writer
        .finish(&DemoMetadata {
            format_version: clfd_data::FORMAT_VERSION,
            index: 2,
            seed: 0,
            split: "test".into(),
            success: true,
            cameras: cameras(),
            width: W * 2,
            height: H,
            image_encoding: ImageEncoding::Raw,
            steps: 1,
            stage_boundary: None,
            control_hz: 20.0,
            has_robot_state: false,
            software: "test".into(),
            time_origin_ns: 0,
        })
        .unwrap();
    std::fs::copy(&path, DemoStore::demo_path(&dir, 2)).unwrap();
    std::fs::copy(DemoStore::demo_path(&dir, 1), dir.join("demo_1.mcap")).unwrap();
    std::fs::write(dir.join("demo_00003.mcap.partial"), b"half").unwrap();
    std::fs::remove_file(DemoStore::demo_path(&dir, 0)).unwrap();
    let report = problems(&dir);
    for expected in [
        "demo_00002.mcap: not a readable MCAP demo: does not belong to this data set: 32x12",
        "demo_1.mcap: not a readable MCAP demo: not a demo file name",
        "demo_00003.mcap.partial: not a readable MCAP demo: left by an interrupted write",
        "plans 3 demos but 1 are missing (first: [0])",
    ] {
        assert!(report.contains(expected), "{expected}\n---\n{report}");
    }
    let opened = DemoStore::open(&dir).err().expect("refused").to_string();
    assert!(opened.contains("demo_00002.mcap"), "{opened}");
}

#[test]
fn files_without_phases_read_as_minus_one_and_unknown_phases_are_corrupt() {
    let dir = temp_dir("phases");
    // A file written before phases existed: the field is absent (empty).
    let old = write_demo_with(&dir, 0, 6, ImageEncoding::Raw, |step| {
        let mut r = robot_record(step);
        r.task.phase.clear();
        r
    });
    let states = DemoFile::open(&old).unwrap().states().unwrap();
    assert_eq!(states.phase, vec![-1; 6]);
    assert_eq!(states.stage.len(), 6, "the rest still reads");
    let bad = write_demo_with(&dir, 1, 6, ImageEncoding::Raw, |step| {
        let mut r = robot_record(step);
        if step == 4 {
            r.task.phase = "dance".into();
        }
        r
    });
    let err = DemoFile::open(&bad)
        .unwrap()
        .states()
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("dance") && err.contains("step 4"),
        "the error names the phase and step: {err}"
    );
}
