//! Physics-only stepping speed of the default scene, as a ratio against real time.
//!
//!     cargo bench -p clfd-sim --bench physics
//!
//! Runs the scripted demonstrator over a few seeds (the realistic load: grasping, carrying)
//! and reports control steps per second, physics steps per second, and how many times faster
//! than real time that is (one control step is 1 / control_hz simulated seconds).

use std::time::Instant;

use clfd_sim::{record_demo, SceneConfig, World};

fn main() {
    let config = SceneConfig::default();
    let substeps = config.substeps();
    let control_hz = config.physics.control_hz as f64;
    let mut world = World::new(config).expect("the bundled Panda loads");
    let seeds = 20;
    let start = Instant::now();
    let mut control_steps = 0;
    for seed in 0..seeds {
        control_steps += record_demo(&mut world, seed, |_, _, _, _| Ok(()))
            .unwrap()
            .steps;
    }
    let wall = start.elapsed().as_secs_f64();
    let per_s = control_steps as f64 / wall;
    println!("{seeds} demos, {control_steps} control steps in {wall:.2} s");
    println!(
        "control steps/s: {per_s:.0} ({} physics steps/s)",
        (per_s * substeps as f64) as u64
    );
    println!("ratio to real time: {:.1}x", per_s / control_hz);
}
