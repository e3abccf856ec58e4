//! Regression test for #18: Foxglove could not place the cameras or the robot (no camera
//! calibrations, no frame transforms) and showed every demo in 1970 (log times were simulated
//! time); the manifest did not say which robot made the demos.

use std::collections::BTreeMap;
use std::path::PathBuf;

use clfd_data::writer_support::robot_record;
use clfd_data::{
    CameraIntrinsics, DemoFile, DemoMetadata, DemoStore, DemoWriter, FramePose, ImageEncoding,
    Manifest, RobotInfo, StepRecord,
};
use foxglove::messages::{CameraCalibration, FrameTransforms};
use prost::Message as _;

const W: u32 = 8;
const H: u32 = 6;
/// 2026-12-15 00:00:00 UTC.
const ORIGIN: u64 = 1_797_292_800 * 1_000_000_000;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clfd-issue18-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn cameras() -> Vec<String> {
    vec!["front".into(), "wrist".into()]
}

fn intrinsics(f: f64) -> CameraIntrinsics {
    CameraIntrinsics {
        fx: f,
        fy: f,
        cx: 3.5,
        cy: 2.5,
    }
}

fn frames(step: usize) -> Vec<FramePose> {
    vec![
        FramePose {
            parent: "world".into(),
            frame: "panda_hand".into(),
            translation: [0.3, 0.0, 0.5 - step as f32 * 0.01],
            rotation: [1.0, 0.0, 0.0, 0.0],
        },
        FramePose {
            parent: "world".into(),
            frame: "front".into(),
            translation: [1.35, 0.0, 0.5],
            rotation: [0.0, 0.0, 0.0, 1.0],
        },
    ]
}

fn metadata(steps: usize) -> DemoMetadata {
    DemoMetadata {
        format_version: clfd_data::FORMAT_VERSION,
        index: 0,
        seed: 7,
        split: "train".into(),
        success: true,
        cameras: cameras(),
        width: W,
        height: H,
        image_encoding: ImageEncoding::Raw,
        steps,
        stage_boundary: None,
        control_hz: 20.0,
        has_robot_state: true,
        software: "test".into(),
        time_origin_ns: 0, // the writer records its own
    }
}

#[test]
fn calibrations_and_transforms_are_written_at_every_step_at_real_log_times() {
    let dir = temp_dir("foxglove");
    let path = DemoStore::demo_path(&dir, 0);
    let steps = 5;
    let mut writer = DemoWriter::create(&path, &cameras(), W, H, ImageEncoding::Raw, true)
        .unwrap()
        .with_calibrations(vec![intrinsics(10.0), intrinsics(6.0)])
        .unwrap()
        .with_time_origin(ORIGIN);
    let image = vec![9u8; (W * H * 3) as usize];
    for step in 0..steps {
        writer
            .write_step(&StepRecord {
                step: step as u32,
                time_ns: step as u64 * 50_000_000,
                images: &[&image, &image],
                robot: Some(robot_record(step)),
                frames: &frames(step),
            })
            .unwrap();
    }
    writer.finish(&metadata(steps)).unwrap();

    let demo = DemoFile::open(&path).unwrap();
    assert_eq!(demo.metadata().time_origin_ns, ORIGIN);
    assert_eq!(demo.read_image(4, "wrist").unwrap(), image);
    demo.verify().unwrap();

    let bytes = std::fs::read(&path).unwrap();
    let mut times: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        let topic = message.channel.topic.clone();
        let step = times.get(&topic).map_or(0, Vec::len);
        times
            .entry(topic.clone())
            .or_default()
            .push(message.log_time);
        if topic == "/camera/wrist/calibration" {
            let c = CameraCalibration::decode(&message.data[..]).unwrap();
            assert_eq!((c.frame_id.as_str(), c.width, c.height), ("wrist", W, H));
            assert_eq!(c.k, vec![6.0, 0.0, 3.5, 0.0, 6.0, 2.5, 0.0, 0.0, 1.0]);
            assert_eq!(c.p.len(), 12, "step {step}: P is 3x4");
        }
        if topic == "/tf" {
            let tf = FrameTransforms::decode(&message.data[..]).unwrap();
            let hand = &tf.transforms[0];
            assert_eq!(
                (hand.parent_frame_id.as_str(), hand.child_frame_id.as_str()),
                ("world", "panda_hand")
            );
            let z = hand.translation.as_ref().unwrap().z;
            assert!(
                (z - (0.5 - step as f64 * 0.01)).abs() < 1e-6,
                "step {step}: hand z {z}"
            );
            let stamp = hand.timestamp.unwrap();
            let stamp_ns = u64::from(stamp.sec()) * 1_000_000_000 + u64::from(stamp.nsec());
            assert_eq!(
                stamp_ns, message.log_time,
                "step {step}: header stamp = log time"
            );
        }
    }
    let expected: Vec<u64> = (0..steps as u64).map(|s| ORIGIN + s * 50_000_000).collect();
    for topic in [
        "/camera/front/calibration",
        "/camera/wrist/calibration",
        "/tf",
        "/camera/front/image",
        "/task/state",
    ] {
        assert_eq!(times.get(topic), Some(&expected), "log times of {topic}");
    }
}

#[test]
fn frames_without_calibrations_and_calibrations_of_the_wrong_count_are_refused() {
    let dir = temp_dir("refused");
    let path = DemoStore::demo_path(&dir, 0);
    let make = || DemoWriter::create(&path, &cameras(), W, H, ImageEncoding::Raw, false).unwrap();
    let error = make()
        .with_calibrations(vec![intrinsics(1.0)])
        .err()
        .unwrap();
    assert!(
        error.to_string().contains("1 calibrations for 2 cameras"),
        "{error}"
    );
    let error = make()
        .with_calibrations(vec![intrinsics(f64::NAN), intrinsics(1.0)])
        .err()
        .unwrap();
    assert!(error.to_string().contains("finite"), "{error}");
    let image = vec![0u8; (W * H * 3) as usize];
    let error = make()
        .write_step(&StepRecord {
            step: 0,
            time_ns: 0,
            images: &[&image, &image],
            robot: None,
            frames: &frames(0),
        })
        .unwrap_err();
    assert!(
        error.to_string().contains("without calibrations"),
        "{error}"
    );
}

fn manifest() -> Manifest {
    let mut m = Manifest::new(
        cameras(),
        W,
        H,
        ImageEncoding::Raw,
        20.0,
        2,
        [1, 1, 0],
        0,
        "clfd-sim",
    );
    m.time_origin_ns = ORIGIN;
    m.robot = Some(RobotInfo {
        name: "panda".into(),
        urdf: None,
        urdf_sha256: "ab".repeat(32),
    });
    m.scene = Some(serde_json::json!({"physics": {"dt": 0.1f32, "control_hz": 20.0}}));
    m
}

#[test]
fn a_resume_keeps_the_time_origin_and_refuses_another_robot() {
    let dir = temp_dir("manifest");
    assert_eq!(DemoStore::create(&dir, &manifest()).unwrap(), manifest());
    // A later run (a resume, another shard) has another clock: the data set's origin stays.
    let later = Manifest {
        time_origin_ns: ORIGIN + 3_600_000_000_000,
        ..manifest()
    };
    assert_eq!(
        DemoStore::create(&dir, &later).unwrap().time_origin_ns,
        ORIGIN
    );
    let other_robot = Manifest {
        robot: Some(RobotInfo {
            name: "panda".into(),
            urdf: Some("/robots/panda.urdf".into()),
            urdf_sha256: "cd".repeat(32),
        }),
        ..manifest()
    };
    let error = DemoStore::create(&dir, &other_robot)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("robot: ") && error.contains("/robots/panda.urdf"),
        "{error}"
    );
    let other_scene = Manifest {
        scene: Some(serde_json::json!({"physics": {"dt": 0.2}})),
        ..manifest()
    };
    let error = DemoStore::create(&dir, &other_scene)
        .unwrap_err()
        .to_string();
    assert!(error.contains("scene config differs"), "{error}");
}

#[test]
fn a_manifest_written_before_robots_were_recorded_still_opens_and_resumes() {
    let dir = temp_dir("old-manifest");
    let mut old = serde_json::to_value(manifest()).unwrap();
    for key in ["time_origin_ns", "robot", "scene"] {
        old.as_object_mut().unwrap().remove(key);
    }
    std::fs::write(dir.join("manifest.json"), old.to_string()).unwrap();
    let kept = DemoStore::create(&dir, &manifest()).unwrap();
    assert_eq!((kept.time_origin_ns, kept.robot), (0, None));
    assert!(DemoStore::open(&dir).unwrap().demos().is_empty());
}
