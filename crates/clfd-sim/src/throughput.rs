//! How fast the world steps and renders, measured the same way by `cargo bench` and by
//! `python -m clfd.bench.render` (which compares against MuJoCo and PyBullet).

use std::time::Instant;

use crate::{Demonstrator, Renderer, World};

/// Runs scripted demos back to back for about `seconds`; `observe` is handed the world
/// before each control step and returns what to run after it (to overlap rendering with
/// physics). Returns control steps per second.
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
            match world.step(&action) {
                Ok(s) => state = s,
                Err(_) => break,
            }
            after();
            steps += 1;
        }
        seed += 1;
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

/// Control steps per second of the scripted demonstrator, physics and IK only.
pub fn physics_steps_per_second(world: &mut World, seconds: f64) -> f64 {
    steps_per_second(world, seconds, |_| || {})
}

/// Five-view (all cameras) observations per second: one control step plus every camera
/// rendered and read back. `pipelined` overlaps the physics of the step with the rendering
/// of the state before it ([`Renderer::begin`] / [`Renderer::finish`]).
pub fn observations_per_second(
    world: &mut World,
    renderer: &mut Renderer,
    resolution: u32,
    seconds: f64,
    pipelined: bool,
) -> f64 {
    let renderer = std::cell::RefCell::new(renderer);
    if pipelined {
        steps_per_second(world, seconds, |w| {
            let frame = renderer
                .borrow_mut()
                .begin(w, &[], resolution, resolution)
                .ok();
            let renderer = &renderer;
            move || {
                if let Some(frame) = frame {
                    let _ = renderer.borrow_mut().finish(frame);
                }
            }
        })
    } else {
        steps_per_second(world, seconds, |w| {
            let _ = renderer.borrow_mut().render(w, &[], resolution, resolution);
            || {}
        })
    }
}
