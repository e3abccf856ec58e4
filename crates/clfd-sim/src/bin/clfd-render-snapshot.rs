//! Writes a PNG contact sheet of every camera for one seed and control step.
//!
//!     clfd-render-snapshot [--seed N] [--step K] [--res R] [--config scene.toml] [--out FILE]
//!
//! The scripted demonstrator drives the world to step K (0 = just after the reset); the views
//! are laid side by side in the order of the config's cameras (by default wrist, front, top,
//! overhead, right).

use std::path::PathBuf;
use std::process::ExitCode;

use clfd_sim::{Demonstrator, Renderer, SceneConfig, World};

struct Args {
    seed: u64,
    step: u64,
    res: u32,
    config: Option<PathBuf>,
    out: PathBuf,
}

fn parse() -> Result<Args, String> {
    let mut args = Args {
        seed: 0,
        step: 60,
        res: 128,
        config: None,
        out: PathBuf::from("contact_sheet.png"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--seed" => args.seed = value()?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--step" => args.step = value()?.parse().map_err(|e| format!("--step: {e}"))?,
            "--res" => args.res = value()?.parse().map_err(|e| format!("--res: {e}"))?,
            "--config" => args.config = Some(value()?.into()),
            "--out" => args.out = value()?.into(),
            "-h" | "--help" => {
                println!("usage: clfd-render-snapshot [--seed N] [--step K] [--res R] [--config F] [--out F]");
                std::process::exit(0);
            }
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(args)
}

fn run() -> Result<(), String> {
    let args = parse()?;
    let config = match &args.config {
        Some(path) => SceneConfig::from_toml_file(path).map_err(|e| e.to_string())?,
        None => SceneConfig::default(),
    };
    let mut world = World::new(config).map_err(|e| e.to_string())?;
    let mut state = world.reset(args.seed);
    let mut demonstrator = Demonstrator::new(&state);
    while state.step < args.step && !demonstrator.done() {
        let action = demonstrator.act(&world);
        state = world.step(&action).map_err(|e| e.to_string())?;
    }
    let mut renderer = Renderer::new(&world).map_err(|e| e.to_string())?;
    let images = renderer
        .render(&world, &[], args.res, args.res)
        .map_err(|e| e.to_string())?;
    let sheet = clfd_sim::contact_sheet(&images);
    sheet.write_png(&args.out).map_err(|e| e.to_string())?;
    println!(
        "wrote {} ({} views at {r}x{r}, seed {}, step {}, stage {:?}, {} on {})",
        args.out.display(),
        images.len(),
        args.seed,
        state.step,
        state.stage,
        format!("{:?}", renderer.lod()).to_lowercase(),
        renderer.adapter(),
        r = args.res,
    );
    Ok(())
}

fn main() -> ExitCode {
    clfd_sim::ensure_runtime_dir();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("clfd-render-snapshot: {e}");
            ExitCode::FAILURE
        }
    }
}
