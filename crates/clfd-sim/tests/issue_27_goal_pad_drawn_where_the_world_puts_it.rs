//! Regression test for #27: the goal pad was an `Attachment::World` visual whose pose was
//! copied into the scene when the renderer was made, so every demo of a data set (one renderer
//! per worker) and every env episode (one renderer per `Sim`) showed the pad at the first
//! seed's goal while the box was put down elsewhere. These tests read pixels: the goal and the
//! box, projected through each camera, must land on green and red, for one renderer kept across
//! resets, restores and whole demos.

use clfd_sim::{record_demo, Renderer, SceneConfig, World};

const SIDE: u32 = 96;

fn renderer(world: &World) -> Renderer {
    static RUNTIME_DIR: std::sync::Once = std::sync::Once::new();
    RUNTIME_DIR.call_once(clfd_sim::ensure_runtime_dir);
    Renderer::new(world).expect("an adapter (apt install mesa-vulkan-drivers)")
}

fn pixel(image: &clfd_sim::Image, (col, row): (u32, u32)) -> [u8; 3] {
    let at = ((row * image.width + col) * 3) as usize;
    [image.rgb[at], image.rgb[at + 1], image.rgb[at + 2]]
}

fn is_red([r, g, b]: [u8; 3]) -> bool {
    let (r, g, b) = (u32::from(r), u32::from(g), u32::from(b));
    r > 60 && r > 2 * g && r > 2 * b
}

fn is_green([r, g, b]: [u8; 3]) -> bool {
    let (r, g, b) = (u32::from(r), u32::from(g), u32::from(b));
    g > 50 && 2 * g > 3 * r && 2 * g > 3 * b
}

/// The robot is grey and black: a pixel of it in front of the pad or the box hides them,
/// where table (brown) or sky (blue) there means they were drawn somewhere else.
fn is_robot([r, g, b]: [u8; 3]) -> bool {
    r.max(g).max(b) - r.min(g).min(b) <= 15
}

/// The pad's centre and four points inset from its corners by a box width: at least one of
/// them is outside the box's footprint wherever on the pad the box rests.
fn pad_points(world: &World) -> Vec<[f32; 3]> {
    let goal = world.goal_pose().translation;
    let c = world.config();
    let inset = c.goal.size / 2.0 - c.cube.size / 2.0;
    let z = c.goal.thickness;
    let mut points = vec![[goal.x, goal.y, z]];
    for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        points.push([goal.x + sx * inset, goal.y + sy * inset, z]);
    }
    points
}

/// (objects in view, of them seen unoccluded) over the pad and the box in every camera.
#[derive(Default, Debug, Clone, Copy)]
struct Seen {
    in_view: usize,
    visible: usize,
}

/// Every camera in which the pad or the box is in view shows it in its colour, or the robot
/// in front of it; never the table or the sky.
fn check_pixels(world: &World, renderer: &mut Renderer, label: &str) -> Seen {
    let images = renderer.render(world, &[], SIDE, SIDE).unwrap();
    let state = world.state();
    let mut seen = Seen::default();
    for image in &images {
        let camera = image.camera.as_str();
        let project = |p: [f32; 3]| renderer.project(world, camera, p, SIDE, SIDE);
        let pad: Vec<_> = pad_points(world).into_iter().filter_map(project).collect();
        let colours: Vec<_> = pad.iter().map(|&at| pixel(image, at)).collect();
        if !pad.is_empty() {
            seen.in_view += 1;
            if colours.iter().any(|&c| is_green(c)) {
                seen.visible += 1;
            } else {
                assert!(
                    colours.iter().all(|&c| is_robot(c) || is_red(c)),
                    "{label}, {camera}: the goal pad's points {pad:?} show {colours:?}: no green, \
                     and not hidden by the robot or the box"
                );
            }
        }
        if let Some(at) = project(state.box_position) {
            seen.in_view += 1;
            let colour = pixel(image, at);
            if is_red(colour) {
                seen.visible += 1;
            } else {
                assert!(
                    is_robot(colour),
                    "{label}, {camera}: the box centre {at:?} is {colour:?}: not red, and not \
                     hidden by the robot"
                );
            }
        }
    }
    seen
}

fn add(a: Seen, b: Seen) -> Seen {
    Seen {
        in_view: a.in_view + b.in_view,
        visible: a.visible + b.visible,
    }
}

/// Most objects in view are unoccluded, so the colour checks above checked something.
fn assert_mostly_visible(seen: Seen, label: &str) {
    assert!(
        seen.visible * 4 >= seen.in_view * 3 && seen.visible > 0,
        "{label}: only {} of {} objects in view were unoccluded",
        seen.visible,
        seen.in_view
    );
}

#[test]
fn one_renderer_draws_the_pad_where_each_reset_puts_it() {
    let mut world = World::new(SceneConfig::default()).unwrap();
    let mut renderer = renderer(&world);
    let mut seen = Seen::default();
    for seed in 0..20 {
        world.reset(seed);
        let now = check_pixels(&world, &mut renderer, &format!("reset to seed {seed}"));
        assert!(
            now.in_view >= 8,
            "seed {seed}: only {now:?} objects in view"
        );
        seen = add(seen, now);
    }
    assert_mostly_visible(seen, "20 resets");
}

#[test]
fn a_restored_world_is_drawn_as_restored() {
    let mut world = World::new(SceneConfig::default()).unwrap();
    world.reset(7);
    let snapshot = world.snapshot();
    let mut renderer = renderer(&world);
    world.reset(8);
    let before = check_pixels(&world, &mut renderer, "seed 8");
    world.restore(&snapshot).unwrap();
    assert_eq!(world.seed(), 7);
    let after = check_pixels(&world, &mut renderer, "seed 7 restored after seed 8");
    assert_mostly_visible(add(before, after), "a reset and a restore");
}

#[test]
fn every_demo_ends_with_the_box_drawn_on_the_pad() {
    // As generation does it: one world and one renderer for a run of demos.
    let mut world = World::new(SceneConfig::default()).unwrap();
    let mut renderer = renderer(&world);
    let mut seen = Seen::default();
    for seed in 0..4 {
        let mut first = true;
        let summary = record_demo(&mut world, seed, |world, _, _, _| {
            if first {
                let now = check_pixels(world, &mut renderer, &format!("seed {seed}, step 0"));
                seen = add(seen, now);
                first = false;
            }
            Ok(())
        })
        .unwrap();
        assert!(summary.success, "seed {seed}: the demonstrator failed");
        assert!(
            world.state().success,
            "seed {seed}: the box is not on the goal"
        );
        let now = check_pixels(&world, &mut renderer, &format!("seed {seed}, last step"));
        seen = add(seen, now);
    }
    assert_mostly_visible(seen, "4 demos");
}

#[test]
fn random_cameras_show_the_pad_and_the_box_where_the_world_puts_them() {
    // The cameras of #28, drawn per seed, get the same pixel check.
    let mut config = SceneConfig::default();
    config.random_cameras.count = 8;
    let mut world = World::new(config).unwrap();
    let mut renderer = renderer(&world);
    let mut seen = Seen::default();
    for seed in 0..20 {
        world.reset(seed);
        seen = add(
            seen,
            check_pixels(&world, &mut renderer, &format!("seed {seed}")),
        );
    }
    // 13 cameras and 2 objects a seed: the random views frame the workspace, so most see both.
    assert!(seen.in_view >= 20 * 20, "only {seen:?} objects in view");
    assert_mostly_visible(seen, "20 seeds of 8 random cameras");
}
