//! Five-view observations per second, physics included, against physics-only stepping.
//!
//!     cargo bench -p clfd-sim --bench render
//!
//! One observation = one control step of the world (the demonstrator's action: IK + 12
//! physics steps) + all five cameras rendered and read back. Printed at 128x128 and 224x224
//! for each level of detail, beside physics-only control steps/s measured in the same run.
//! `python -m clfd.bench.render` measures the same and runs MuJoCo and PyBullet beside it.

use clfd_sim::throughput::{observations_per_second, physics_steps_per_second};
use clfd_sim::{Lod, Renderer, SceneConfig, World};

fn main() {
    let mut world = World::new(SceneConfig::default()).expect("the bundled Panda loads");
    let physics = physics_steps_per_second(&mut world, 3.0);
    println!("physics only: {physics:.0} control steps/s");
    for lod in [Lod::Low, Lod::Full] {
        let mut config = SceneConfig::default();
        config.render.lod = Some(lod);
        let mut world = World::new(config).expect("the bundled Panda loads");
        let mut renderer = Renderer::new(&world).expect("an adapter");
        for res in [128u32, 224] {
            let sequential = observations_per_second(&mut world, &mut renderer, res, 3.0, false);
            let pipelined = observations_per_second(&mut world, &mut renderer, res, 3.0, true);
            println!(
                "{lod:?} ({} triangles/view) {res}x{res}: {pipelined:.0} five-view observations/s \
                 pipelined, {sequential:.0} sequential ({:.2} of physics-only; on {})",
                renderer.triangles(),
                pipelined / physics,
                renderer.adapter()
            );
        }
    }
}
