//! The renderer on whatever adapter is here (llvmpipe in CI).

use clfd_sim::{Action, Renderer, SceneConfig, SimError, World};

/// A renderer made as the binaries and the Python module make one, after
/// `ensure_runtime_dir`: without it Mesa printed its `XDG_RUNTIME_DIR` complaint twice for every
/// renderer made here. Once, before any renderer: it sets an environment variable.
fn renderer(world: &World) -> Result<Renderer, SimError> {
    static RUNTIME_DIR: std::sync::Once = std::sync::Once::new();
    RUNTIME_DIR.call_once(clfd_sim::ensure_runtime_dir);
    Renderer::new(world)
}

fn world_and_renderer(config: SceneConfig) -> (World, Renderer) {
    let world = World::new(config).unwrap();
    let renderer = renderer(&world).expect("an adapter (apt install mesa-vulkan-drivers)");
    (world, renderer)
}

fn is_red(px: &[u8]) -> bool {
    // Shaded faces of the box are darker, never less saturated.
    let (r, g, b) = (px[0] as u32, px[1] as u32, px[2] as u32);
    r > 60 && r > 3 * g && r > 3 * b
}

#[test]
fn every_camera_gives_a_non_blank_image() {
    let (world, mut renderer) = world_and_renderer(SceneConfig::default());
    let images = renderer.render(&world, &[], 64, 48).unwrap();
    let names: Vec<&str> = images.iter().map(|i| i.camera.as_str()).collect();
    assert_eq!(names, ["wrist", "front", "top", "overhead", "right"]);
    for image in &images {
        assert_eq!(image.rgb.len(), 64 * 48 * 3);
        let first = &image.rgb[..3];
        let distinct = image.rgb.chunks(3).filter(|p| *p != first).count();
        assert!(
            distinct > 64 * 48 / 10,
            "{} is nearly uniform",
            image.camera
        );
    }
}

#[test]
fn the_red_box_is_where_its_projection_says_in_front_and_top() {
    let (mut world, mut renderer) = world_and_renderer(SceneConfig::default());
    for seed in 0..5 {
        let state = world.reset(seed);
        for camera in ["front", "top"] {
            let image = &renderer.render(&world, &[camera], 128, 128).unwrap()[0];
            let (col, row) = renderer
                .project(&world, camera, state.box_position, 128, 128)
                .expect("the box is in view");
            let at = ((row * 128 + col) * 3) as usize;
            assert!(
                is_red(&image.rgb[at..at + 3]),
                "seed {seed}, {camera}: pixel ({col}, {row}) is {:?}, not red",
                &image.rgb[at..at + 3]
            );
            let red = image.rgb.chunks(3).filter(|p| is_red(p)).count();
            assert!(
                red < 128 * 128 / 4,
                "seed {seed}, {camera}: {red} red pixels"
            );
        }
    }
}

#[test]
fn the_wrist_view_follows_the_hand_and_fixed_views_do_not_follow_camera_edits() {
    let (mut world, mut renderer) = world_and_renderer(SceneConfig::default());
    world.reset(0);
    let before = renderer
        .render(&world, &["wrist", "front"], 64, 64)
        .unwrap();
    let turn = Action {
        joint_velocities: [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        gripper: 1.0,
    };
    for _ in 0..4 {
        world.step(&turn).unwrap();
    }
    let after = renderer.render(&world, &["wrist"], 64, 64).unwrap();
    assert_ne!(
        before[0].rgb, after[0].rgb,
        "the wrist view did not change when the hand moved"
    );

    let mut edited = SceneConfig::default();
    for camera in edited.cameras.iter_mut().filter(|c| c.name == "wrist") {
        camera.fov_y = 30.0;
        camera.eye[0] += 0.05;
    }
    let (mut other, mut other_renderer) = world_and_renderer(edited);
    other.reset(0);
    let edited_views = other_renderer
        .render(&other, &["wrist", "front"], 64, 64)
        .unwrap();
    assert_eq!(
        before[1].rgb, edited_views[1].rgb,
        "front changed with the wrist camera's config"
    );
    assert_ne!(before[0].rgb, edited_views[0].rgb);
}

#[test]
fn rendering_the_same_state_twice_gives_identical_bytes() {
    let (mut world, mut renderer) = world_and_renderer(SceneConfig::default());
    world.reset(7);
    let a = renderer.render(&world, &[], 96, 96).unwrap();
    let b = renderer.render(&world, &[], 96, 96).unwrap();
    assert_eq!(a, b);
    let frame = renderer.begin(&world, &[], 96, 96).unwrap();
    assert_eq!(
        renderer.finish(frame).unwrap(),
        a,
        "begin/finish differs from render"
    );
}

#[test]
fn any_resolution_and_subset_of_cameras() {
    let (world, mut renderer) = world_and_renderer(SceneConfig::default());
    for (w, h) in [(1, 1), (224, 224), (299, 299), (320, 200)] {
        let images = renderer.render(&world, &["top", "right"], w, h).unwrap();
        assert_eq!(images.len(), 2);
        assert!(images.iter().all(|i| i.rgb.len() == (w * h * 3) as usize));
    }
}

#[test]
fn bad_cameras_and_resolutions_are_clear_errors() {
    let (world, mut renderer) = world_and_renderer(SceneConfig::default());
    let err = renderer.render(&world, &["left"], 64, 64).unwrap_err();
    assert!(matches!(err, SimError::UnknownCamera { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("wrist, front, top, overhead, right"),
        "{err}"
    );
    for (w, h) in [(0, 64), (64, 0), (100_000, 64)] {
        let err = renderer.render(&world, &[], w, h).unwrap_err();
        assert!(matches!(err, SimError::Resolution { .. }), "{w}x{h}: {err}");
    }
}

#[test]
fn no_adapter_names_the_backends_tried_and_what_to_install() {
    let mut config = SceneConfig::default();
    config.render.backends = Some("metal".into());
    let world = World::new(config).unwrap();
    let err = renderer(&world).err().expect("no Metal adapter on Linux");
    let message = err.to_string();
    assert!(matches!(err, SimError::NoAdapter { .. }), "{message}");
    assert!(
        message.contains("mesa-vulkan-drivers") && message.contains("METAL"),
        "{message}"
    );
}

#[test]
fn domain_randomization_is_seeded_and_off_by_default() {
    let mut config = SceneConfig::default();
    config.render.randomization = Some(clfd_sim::DomainRandomization::default());
    let (mut world, mut renderer) = world_and_renderer(config);
    let (mut plain, mut plain_renderer) = world_and_renderer(SceneConfig::default());
    let view = |w: &mut World, r: &mut Renderer, seed| {
        w.reset(seed);
        r.render(w, &["front"], 64, 64).unwrap().remove(0).rgb
    };
    let (a, b, a_again) = (
        view(&mut world, &mut renderer, 1),
        view(&mut world, &mut renderer, 2),
        view(&mut world, &mut renderer, 1),
    );
    assert_eq!(a, a_again, "the same seed gave another look");
    assert_ne!(a, b);
    assert_ne!(
        a,
        view(&mut plain, &mut plain_renderer, 1),
        "randomization changed nothing"
    );
    // Off by default: only the box and goal positions depend on the seed, not the background.
    let (p1, p2) = (
        view(&mut plain, &mut plain_renderer, 1),
        view(&mut plain, &mut plain_renderer, 2),
    );
    assert_eq!(
        p1[..3],
        p2[..3],
        "the background corner changed without randomization"
    );
}

#[test]
fn depth_is_the_distance_along_the_view_axis() {
    let (mut world, mut renderer) = world_and_renderer(SceneConfig::default());
    let state = world.reset(0);
    assert!(renderer.render(&world, &["top"], 64, 64).unwrap()[0]
        .depth
        .is_none());
    renderer.set_depth(true);
    let top = renderer.render(&world, &["top"], 64, 64).unwrap().remove(0);
    let depth = top.depth.expect("depth was asked for");
    assert_eq!(depth.len(), 64 * 64);
    // The top camera looks straight down from z = 1.45: the box top (z = 0.05) is 1.40 away.
    let (col, row) = renderer
        .project(&world, "top", state.box_position, 64, 64)
        .unwrap();
    let d = depth[(row * 64 + col) as usize];
    assert!((d - 1.40).abs() < 0.01, "depth at the box is {d}");
    assert!(depth.iter().all(|d| (0.0..5.0).contains(d)));
}

#[test]
fn antialiasing_blends_edges_and_keeps_the_size() {
    let mut config = SceneConfig::default();
    config.render.antialias = true;
    let (world, mut smooth) = world_and_renderer(config);
    let (plain_world, mut plain) = world_and_renderer(SceneConfig::default());
    let a = smooth.render(&world, &["front"], 64, 64).unwrap().remove(0);
    let b = plain
        .render(&plain_world, &["front"], 64, 64)
        .unwrap()
        .remove(0);
    assert_eq!((a.width, a.height, a.rgb.len()), (64, 64, 64 * 64 * 3));
    let colours = |i: &clfd_sim::Image| {
        i.rgb
            .chunks(3)
            .collect::<std::collections::HashSet<_>>()
            .len()
    };
    assert!(
        colours(&a) > colours(&b),
        "supersampling should add blended edge colours"
    );
}

/// Where `point` lands through a camera's recorded optical frame and intrinsics (what
/// Foxglove does with `/tf` and `foxglove.CameraCalibration`): (column, row), pixel centres at
/// integers.
fn pinhole(frame: &clfd_sim::Pose, k: &clfd_data::CameraIntrinsics, point: [f32; 3]) -> [f64; 2] {
    let p = frame.inverse_transform_point(clfd_sim::Vector::from_array(point));
    let (x, y, z) = (f64::from(p.x), f64::from(p.y), f64::from(p.z));
    assert!(z > 0.0, "the point is behind the camera");
    [k.fx * x / z + k.cx, k.fy * y / z + k.cy]
}

#[test]
fn recorded_camera_frames_and_intrinsics_project_like_the_renderer() {
    // Regression test for #18: Foxglove's 3D panel places cameras from these; they must agree
    // with the image, for hand-mounted and randomized cameras too.
    // And for random cameras (#28), whose pose and field of view change per seed.
    let mut config = SceneConfig::default();
    config.render.randomization = Some(Default::default());
    config.random_cameras.count = 3;
    let (mut world, renderer) = world_and_renderer(config);
    let (w, h) = (128u32, 96u32);
    for seed in 0..3 {
        let state = world.reset(seed);
        let frames = renderer.camera_frames(&world);
        assert_eq!(frames.len(), 8, "one optical frame per camera");
        for (camera, frame) in &frames {
            let k = renderer.camera_intrinsics(&world, camera, w, h).unwrap();
            let mut checked = 0;
            for point in [state.box_position, state.goal_position, state.tcp_position] {
                let Some((col, row)) = renderer.project(&world, camera, point, w, h) else {
                    continue; // outside this view
                };
                let [u, v] = pinhole(frame, &k, point);
                // project() floors the continuous position: pixel `col` spans col-0.5..col+0.5
                // in centre coordinates.
                assert!(
                    (u - col as f64).abs() <= 1.0 && (v - row as f64).abs() <= 1.0,
                    "seed {seed}, {camera}: renderer ({col}, {row}), pinhole ({u:.2}, {v:.2})"
                );
                checked += 1;
            }
            assert!(
                checked > 0 || *camera == "wrist",
                "{camera}: nothing in view"
            );
        }
    }
    assert!(renderer
        .camera_intrinsics(&world, "nowhere", w, h)
        .is_none());
}

/// The viewing direction (optical z) of a camera's frame.
fn forward(frame: &clfd_sim::Pose) -> [f32; 3] {
    let z = frame.rotation * clfd_sim::Vector::Z;
    [z.x, z.y, z.z]
}

#[test]
fn random_cameras_are_drawn_per_seed_and_keep_away_from_held_out_views() {
    let mut config = SceneConfig::default();
    config.random_cameras.count = 12;
    let r = config.random_cameras.clone();
    let (mut world, renderer) = world_and_renderer(config);
    let names = renderer.camera_names();
    assert_eq!(names.len(), 17);
    assert_eq!(&names[5..7], ["random0", "random1"]);
    let frames_of = |world: &World| -> Vec<(String, clfd_sim::Pose)> {
        renderer
            .camera_frames(world)
            .into_iter()
            .map(|(name, pose)| (name.to_owned(), pose))
            .collect()
    };
    world.reset(0);
    let first = frames_of(&world);
    let right = forward(&first.iter().find(|(n, _)| n == "right").unwrap().1);
    let mut closest = 180.0f32;
    let mut eyes = Vec::new();
    for seed in 0..20 {
        world.reset(seed);
        for (name, pose) in frames_of(&world).iter().skip(5) {
            let f = forward(pose);
            let cos = f[0] * right[0] + f[1] * right[1] + f[2] * right[2];
            closest = closest.min(cos.clamp(-1.0, 1.0).acos().to_degrees());
            let t = pose.translation;
            let above = t.z - r.target[2];
            let distance = (t - clfd_sim::Vector::from_array(r.target)).length();
            assert!(
                above > 0.0 && distance < r.radius[1] + 0.2 && distance > r.radius[0] - 0.2,
                "seed {seed}, {name}: eye {t:?} is off the shell"
            );
            eyes.push([t.x, t.y, t.z]);
        }
    }
    assert!(
        closest >= r.min_angle_deg,
        "a random camera looks {closest:.1} degrees from the held-out right camera"
    );
    assert!(
        closest < 45.0,
        "no draw came near the right camera: is the shell covered?"
    );
    eyes.sort_by(|a, b| a.partial_cmp(b).unwrap());
    eyes.dedup();
    assert_eq!(
        eyes.len(),
        240,
        "every seed and camera has its own viewpoint"
    );
    world.reset(0);
    let again = frames_of(&world);
    for ((_, a), (_, b)) in first.iter().zip(&again) {
        assert_eq!(
            a.translation, b.translation,
            "the same seed, the same viewpoints"
        );
    }
    world.reset(5);
    let other = frames_of(&world);
    for ((name, a), (_, b)) in first[1..5].iter().zip(&other[1..5]) {
        assert_eq!(
            a.translation, b.translation,
            "{name}: a fixed world camera moved"
        );
    }
}

#[test]
fn bad_random_camera_settings_are_clear_errors() {
    let with = |edit: fn(&mut clfd_sim::RandomCameras)| {
        let mut config = SceneConfig::default();
        config.random_cameras.count = 2;
        edit(&mut config.random_cameras);
        World::new(config)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    assert!(with(|_| {}).is_empty(), "the defaults are valid");
    let wrist = with(|r| r.keep_away_from = vec!["wrist".into()]);
    assert!(wrist.contains("moves with the hand"), "{wrist}");
    let unknown = with(|r| r.keep_away_from = vec!["left".into()]);
    assert!(unknown.contains("no camera \"left\""), "{unknown}");
    for bad in [
        with(|r| r.elevation_deg = [10.0, 95.0]),
        with(|r| r.radius = [1.0, 0.5]),
        with(|r| r.min_angle_deg = 90.0),
    ] {
        assert!(bad.contains("random_cameras: needs"), "{bad}");
    }
    // A shell the held-out view nearly covers: redrawing could not keep away from it.
    let covered = with(|r| {
        r.azimuth_deg = [-100.0, -80.0];
        r.elevation_deg = [10.0, 30.0];
    });
    assert!(
        covered.contains("degrees away from [\"right\"]"),
        "{covered}"
    );
    let below = with(|r| r.elevation_deg = [0.0, 10.0]);
    assert!(below.contains("above the table"), "{below}");
    // Without random cameras their settings do not matter: a scene without a right camera.
    let mut no_right = SceneConfig::default();
    no_right.cameras.retain(|c| c.name != "right");
    assert!(
        World::new(no_right).is_ok(),
        "keep_away_from checked with no random camera"
    );
    let mut clash = SceneConfig::default();
    clash.random_cameras.count = 1;
    clash.cameras[1].name = "random0".into();
    let err = World::new(clash)
        .err()
        .expect("two cameras named random0")
        .to_string();
    assert!(err.contains("defined twice"), "{err}");
}
