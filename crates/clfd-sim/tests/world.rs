//! The world's API: determinism, snapshots, bad input, URDF loading.

use std::path::PathBuf;

use clfd_sim::{record_demo, Action, Phase, SceneConfig, SimError, Stage, World};

fn world() -> World {
    World::new(SceneConfig::default()).expect("the bundled Panda loads")
}

fn wiggle(step: u64) -> Action {
    let t = step as f32 * 0.3;
    Action {
        joint_velocities: [
            t.sin(),
            0.5 * t.cos(),
            -0.3,
            0.2 * t.sin(),
            0.4,
            -0.6 * t.cos(),
            1.0,
        ],
        gripper: if step % 10 < 5 { -1.0 } else { 1.0 },
    }
}

#[test]
fn reset_places_box_and_goal_apart_inside_the_region() {
    let mut w = world();
    let c = SceneConfig::default();
    for seed in 0..200 {
        let s = w.reset(seed);
        let (b, g) = (s.box_position, s.goal_position);
        let d = ((b[0] - g[0]).powi(2) + (b[1] - g[1]).powi(2)).sqrt();
        assert!(
            d >= c.placement.min_separation,
            "seed {seed}: box and goal {d} m apart"
        );
        for p in [b, g] {
            assert!(
                (c.placement.x_range[0]..=c.placement.x_range[1]).contains(&p[0]),
                "seed {seed}: {p:?}"
            );
            assert!(
                (c.placement.y_range[0]..=c.placement.y_range[1]).contains(&p[1]),
                "seed {seed}: {p:?}"
            );
        }
        assert_eq!(s.stage, Stage::Pick);
        assert!(!s.success);
    }
    assert_ne!(w.reset(1).box_position, w.reset(2).box_position);
}

#[test]
fn reset_puts_the_arm_in_its_start_pose() {
    let mut w = world();
    let s = w.reset(3);
    let start = SceneConfig::default().robot.start_joints;
    for (q, want) in s.joint_positions.iter().zip(start) {
        assert!(
            (q - want).abs() < 1e-4,
            "{:?} vs {start:?}",
            s.joint_positions
        );
    }
}

#[test]
fn same_seed_and_actions_give_bit_identical_states() {
    let run = || {
        let mut w = world();
        w.reset(11);
        (0..60)
            .map(|i| w.step(&wiggle(i)).unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn restoring_a_snapshot_reproduces_the_following_steps_exactly() {
    let mut w = world();
    w.reset(5);
    for i in 0..30 {
        w.step(&wiggle(i)).unwrap();
    }
    let snapshot = w.snapshot();
    let first: Vec<_> = (30..60).map(|i| w.step(&wiggle(i)).unwrap()).collect();
    w.reset(99);
    let bytes = snapshot.as_bytes().to_vec();
    w.restore(&clfd_sim::Snapshot::from_bytes(bytes)).unwrap();
    let again: Vec<_> = (30..60).map(|i| w.step(&wiggle(i)).unwrap()).collect();
    assert_eq!(first, again);
}

#[test]
fn corrupt_snapshot_is_an_error() {
    let mut w = world();
    let err = w
        .restore(&clfd_sim::Snapshot::from_bytes(vec![1, 2, 3]))
        .err()
        .unwrap();
    assert!(matches!(err, SimError::Snapshot(_)), "{err}");
}

#[test]
fn nan_or_infinite_actions_are_errors_and_change_nothing() {
    let mut w = world();
    let before = w.reset(0);
    let mut a = wiggle(0);
    a.joint_velocities[3] = f32::NAN;
    assert!(
        matches!(w.step(&a), Err(SimError::InvalidAction(m)) if m.contains("joint velocity 3"))
    );
    let mut a = wiggle(0);
    a.gripper = f32::INFINITY;
    assert!(matches!(w.step(&a), Err(SimError::InvalidAction(_))));
    assert_eq!(w.state(), before);
}

#[test]
fn wrong_length_actions_are_errors() {
    let err = Action::from_slice(&[0.0; 7]).unwrap_err();
    assert!(err.to_string().contains("expected 8 values"), "{err}");
    assert!(Action::from_slice(&[0.0; 8]).is_ok());
}

#[test]
fn velocities_beyond_the_panda_limits_are_clipped() {
    let mut w = world();
    let start = w.reset(0);
    let (_, _, limits) = w.joint_limits();
    let fast = Action {
        joint_velocities: [100.0, -100.0, 100.0, 100.0, -100.0, 100.0, 100.0],
        gripper: 1.0,
    };
    let steps = 6;
    let mut s = start.clone();
    for _ in 0..steps {
        s = w.step(&fast).unwrap();
    }
    let period = steps as f32 / SceneConfig::default().physics.control_hz;
    for (j, limit) in limits.iter().enumerate() {
        let moved = (s.joint_positions[j] - start.joint_positions[j]).abs();
        assert!(
            moved <= limit * period + 0.01,
            "joint {j} moved {moved} rad in {period} s"
        );
        assert!(
            moved > 0.5 * limit * period,
            "joint {j} barely moved ({moved})"
        );
    }
}

#[test]
fn unreadable_urdf_is_an_error_naming_the_file() {
    let mut config = SceneConfig::default();
    config.robot.urdf = Some(PathBuf::from("/nonexistent/panda.urdf"));
    let err = World::new(config).err().unwrap();
    assert!(err.to_string().contains("/nonexistent/panda.urdf"), "{err}");

    let dir = std::env::temp_dir().join(format!("clfd-sim-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("garbage.urdf");
    std::fs::write(&garbage, "<robot><link").unwrap();
    let mut config = SceneConfig::default();
    config.robot.urdf = Some(garbage.clone());
    let err = World::new(config).err().unwrap();
    assert!(
        matches!(err, SimError::Urdf { ref path, .. } if *path == garbage),
        "{err}"
    );
}

#[test]
fn missing_mesh_is_an_error_not_a_silent_drop() {
    let dir = std::env::temp_dir().join(format!("clfd-sim-mesh-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let urdf = clfd_sim::bundled_panda_urdf().replacen(
        r#"<collision><origin xyz="0 0 0.125" rpy="0 0 0"/><geometry><capsule radius="0.07" length="0.15"/></geometry></collision>"#,
        r#"<collision><geometry><mesh filename="package://panda_description/meshes/link0.stl"/></geometry></collision>"#,
        1,
    );
    assert!(urdf.contains("link0.stl"));
    let path = dir.join("panda.urdf");
    std::fs::write(&path, urdf).unwrap();
    let mut config = SceneConfig::default();
    config.robot.urdf = Some(path);
    let err = World::new(config).err().unwrap();
    assert!(
        matches!(err, SimError::Mesh { ref mesh, .. } if mesh.contains("link0.stl")),
        "{err}"
    );
}

#[test]
fn urdf_that_is_not_panda_like_is_refused() {
    let dir = std::env::temp_dir().join(format!("clfd-sim-arm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("one_link.urdf");
    std::fs::write(&path, r#"<robot name="r"><link name="a"/></robot>"#).unwrap();
    let mut config = SceneConfig::default();
    config.robot.urdf = Some(path);
    let err = World::new(config).err().unwrap();
    assert!(matches!(err, SimError::NotPandaLike { .. }), "{err}");
}

#[test]
fn config_round_trips_through_toml_and_rejects_overlapping_placement() {
    let dir = std::env::temp_dir().join(format!("clfd-sim-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("scene.toml");
    std::fs::write(
        &path,
        "[physics]\ncontrol_hz = 10.0\n[placement]\nmin_separation = 0.01\n",
    )
    .unwrap();
    let err = SceneConfig::from_toml_file(&path).unwrap_err();
    assert!(err.to_string().contains("min_separation"), "{err}");
    std::fs::write(&path, "[physics]\ncontrol_hz = 10.0\n").unwrap();
    let config = SceneConfig::from_toml_file(&path).unwrap();
    assert_eq!(config.physics.control_hz, 10.0);
    assert_eq!(config.substeps(), 24);
    std::fs::write(&path, "[physics]\nno_such_field = 1\n").unwrap();
    assert!(SceneConfig::from_toml_file(&path).is_err());
}

#[test]
fn a_recorded_demo_labels_pick_then_place() {
    let mut w = world();
    let mut stages = Vec::new();
    let summary = record_demo(&mut w, 0, |_, s, _, _| {
        stages.push(s.stage);
        Ok(())
    })
    .unwrap();
    assert!(summary.success, "{summary:?}");
    let boundary = summary.stage_boundary.unwrap();
    assert!(stages[..boundary].iter().all(|s| *s == Stage::Pick));
    assert!(stages[boundary..].iter().all(|s| *s == Stage::Place));
    assert_eq!(stages.len(), summary.steps);
}

#[test]
fn a_recorded_demo_runs_every_phase_once_in_order() {
    let mut w = world();
    let mut phases = Vec::new();
    let mut grippers = Vec::new();
    let summary = record_demo(&mut w, 0, |_, s, _, phase| {
        phases.push(phase);
        grippers.push(s.gripper_command);
        Ok(())
    })
    .unwrap();
    assert!(summary.success, "{summary:?}");
    assert_eq!(phases.len(), summary.steps);
    assert_eq!(phases[0], Phase::Approach, "the reset state");
    // Runs of equal phases, in order: each phase exactly once, in the script's order.
    let mut runs: Vec<Phase> = phases.clone();
    runs.dedup();
    assert_eq!(runs, Phase::ALL.to_vec(), "phase sequence {runs:?}");
    // The gripper commands follow the phases: closed from close to lower, open otherwise.
    for (step, (phase, g)) in phases.iter().zip(&grippers).enumerate().skip(1) {
        let closed = matches!(
            phase,
            Phase::Close | Phase::Lift | Phase::Carry | Phase::Lower
        );
        assert_eq!(
            *g < 0.0,
            closed,
            "step {step}: phase {phase:?}, gripper {g}"
        );
    }
    // The stage switch (the box 2 cm up) happens during the lift.
    let boundary = summary.stage_boundary.unwrap();
    assert_eq!(
        phases[boundary],
        Phase::Lift,
        "stage boundary at step {boundary}"
    );
    for phase in Phase::ALL {
        assert_eq!(Phase::from_name(phase.name()), Some(phase));
    }
    assert_eq!(Phase::from_name(""), None);
}
