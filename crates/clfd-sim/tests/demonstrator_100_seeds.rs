//! The scripted demonstrator over 100 seeds: success, grip and table contact.

use clfd_sim::{record_demo, SceneConfig, Stage, World};

#[test]
fn demonstrator_succeeds_on_99_of_100_seeds_without_slipping() {
    let mut world = World::new(SceneConfig::default()).unwrap();
    let half = SceneConfig::default().cube.size / 2.0;
    let mut successes = 0;
    let mut worst_penetration = 0.0f32;
    for seed in 0..100 {
        let mut carry_offset: Option<[f32; 3]> = None;
        let mut worst_slip = 0.0f32;
        let summary = record_demo(&mut world, seed, |_, s, _, _| {
            worst_penetration = worst_penetration.max(half - s.box_position[2]);
            // The carry: placing, gripper closed, hand above the lift height.
            if s.stage == Stage::Place && s.gripper_command < 0.0 && s.tcp_position[2] > 0.1 {
                let offset = [0, 1, 2].map(|i| s.box_position[i] - s.tcp_position[i]);
                let first = *carry_offset.get_or_insert(offset);
                let slip = (0..3)
                    .map(|i| (offset[i] - first[i]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                worst_slip = worst_slip.max(slip);
                assert!(
                    s.grasped,
                    "seed {seed} step {}: box left the grip during the carry",
                    s.step
                );
            }
            Ok(())
        })
        .unwrap();
        assert!(
            worst_slip < 0.005,
            "seed {seed}: box slipped {worst_slip} m in the grip"
        );
        if summary.success {
            successes += 1;
        } else {
            eprintln!("seed {seed} failed: {:?}", summary.failure);
        }
    }
    assert!(successes >= 99, "{successes}/100 demos succeeded");
    assert!(
        worst_penetration < 0.002,
        "box went {worst_penetration} m into the table"
    );
}
