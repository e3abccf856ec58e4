//! Five-view observations per second, physics included, against physics-only stepping.
//!
//!     cargo bench -p clfd-sim --bench render
//!
//! One observation = one control step of the world (the demonstrator's action: IK + 12
//! physics steps) + all five cameras rendered and read back. Printed at 128x128 and 224x224
//! for each level of detail, beside physics-only control steps/s measured in the same run.

use std::time::Instant;

use clfd_sim::{Demonstrator, Lod, Renderer, SceneConfig, World};

/// Runs demos back to back for about `seconds`; `observe` is handed the world before each
/// control step and returns a closure run after it (to overlap rendering with physics).
fn steps_per_second<F: FnOnce()>(
    world: &mut World,
    seconds: f64,
    mut observe: impl FnMut(&World) -> F,
) -> f64 {
    let start = Instant::now();
    let (mut steps, mut seed) = (0u64, 0u64);
    while start.elapsed().as_secs_f64() < seconds {
        let mut state = world.reset(seed);
        let mut demonstrator = Demonstrator::new(&state);
        while !demonstrator.done() && state.step < 300 && start.elapsed().as_secs_f64() < seconds {
            let action = demonstrator.act(world);
            let after = observe(world);
            state = world.step(&action).expect("finite actions");
            after();
            steps += 1;
        }
        seed += 1;
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let mut world = World::new(SceneConfig::default()).expect("the bundled Panda loads");
    let physics = steps_per_second(&mut world, 3.0, |_| || {});
    println!("physics only: {physics:.0} control steps/s");
    for lod in [Lod::Low, Lod::Full] {
        let mut config = SceneConfig::default();
        config.render.lod = Some(lod);
        let mut world = World::new(config).expect("the bundled Panda loads");
        let mut renderer = Renderer::new(&world).expect("an adapter");
        for res in [128u32, 224] {
            let renderer = std::cell::RefCell::new(&mut renderer);
            // Sequential: render, then step.
            let sequential = steps_per_second(&mut world, 3.0, |w| {
                renderer
                    .borrow_mut()
                    .render(w, &[], res, res)
                    .expect("render");
                || {}
            });
            // Pipelined: start rendering this state, step the physics meanwhile, then collect.
            let rate = steps_per_second(&mut world, 3.0, |w| {
                let frame = renderer
                    .borrow_mut()
                    .begin(w, &[], res, res)
                    .expect("render");
                let renderer = &renderer;
                move || {
                    renderer.borrow_mut().finish(frame).expect("render");
                }
            });
            let renderer = renderer.into_inner();
            println!(
                "{lod:?} ({} triangles/view) {res}x{res}: {rate:.0} five-view observations/s \
                 pipelined, {sequential:.0} sequential ({:.2} of physics-only; {} on {})",
                renderer.triangles(),
                rate / physics,
                format!("{:?}", renderer.lod()).to_lowercase(),
                renderer.adapter()
            );
        }
    }
}
