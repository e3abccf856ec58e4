//! Regression test for #3: with Rapier's default 2 cm contact prediction distance, the open
//! fingers descending around the box produced speculative contacts that pushed the box up to
//! 6 mm into the table (and tilted it) while they were still 1.3 cm away from it.

use clfd_sim::{record_demo, SceneConfig, World};

#[test]
fn open_fingers_descending_around_the_box_do_not_push_it() {
    let mut world = World::new(SceneConfig::default()).unwrap();
    let half = SceneConfig::default().cube.size / 2.0;
    // Seed 5 was one of the worst before the fix.
    record_demo(&mut world, 5, |_, s, _, _| {
        if s.gripper_command > 0.0 && s.stage == clfd_sim::Stage::Pick {
            let sunk = half - s.box_position[2];
            assert!(sunk < 0.001, "step {}: box {sunk} m into the table", s.step);
        }
        Ok(())
    })
    .unwrap();
}
