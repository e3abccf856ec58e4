//! Generates a demo data set, or checks one.
//!
//!     clfd-gen-demos --out DIR [--demos N] [--res R] [--cameras all|wrist,front,...]
//!                    [--seed S] [--jobs N] [--shard i/n] [--png] [--splits train/val/test]
//!                    [--config scene.toml] [--robot-urdf auto|bundled|PATH]
//!                    [--random-cameras K]
//!     clfd-gen-demos --check DIR          (or --out DIR --check)
//!
//! The defaults are [`GenerateOptions::default`]'s (`--help` prints them).
//!
//! A rerun with the same settings resumes: completed demos are kept, a partial one redone.
//! The robot is resolved as `clfd gen-demos` resolves it (`clfd_sim::resolve_robot_urdf`) and
//! recorded in the manifest.

use std::path::PathBuf;
use std::process::ExitCode;

use clfd_data::{DemoStore, ImageEncoding};
use clfd_sim::{
    generate, python_site_packages, resolve_robot_urdf, robot_choice, robot_info, GenerateOptions,
    SceneConfig,
};

fn usage() -> String {
    let d = GenerateOptions::default();
    format!(
        "usage: clfd-gen-demos --out DIR [--demos {}] [--res {}] [--cameras all|a,b] \
         [--seed {}] [--jobs N (0 = one per core)] [--shard {}/{}] [--png] \
         [--splits {}] [--config F] [--robot-urdf auto|bundled|PATH] \
         [--random-cameras K (cameras random0.. at viewpoints drawn per demo; the config's \
         [random_cameras] sets their distribution)]\n       \
         clfd-gen-demos --check DIR",
        d.demos,
        d.resolution,
        d.seed,
        d.shard.0,
        d.shard.1,
        d.splits.map(|s| s.to_string()).join("/"),
    )
}

fn run() -> Result<ExitCode, String> {
    let mut it = std::env::args().skip(1).peekable();
    let mut out: Option<PathBuf> = None;
    let mut check: Option<PathBuf> = None;
    let mut robot_urdf: Option<String> = None;
    let mut random_cameras: Option<usize> = None;
    let mut options = GenerateOptions::default();
    while let Some(flag) = it.next() {
        let mut value = || {
            it.next()
                .ok_or(format!("{flag} needs a value\n{}", usage()))
        };
        let number = |s: String, what: &str| s.parse::<usize>().map_err(|e| format!("{what}: {e}"));
        match flag.as_str() {
            "--out" => out = Some(value()?.into()),
            // `--check DIR`, or `--out DIR --check` (the forms `clfd gen-demos` takes too).
            "--check" => {
                check = Some(match it.next_if(|v| !v.starts_with("--")) {
                    Some(dir) => dir.into(),
                    None => PathBuf::new(),
                })
            }
            "--demos" => options.demos = number(value()?, "--demos")?,
            "--res" => options.resolution = number(value()?, "--res")? as u32,
            "--seed" => options.seed = number(value()?, "--seed")? as u64,
            "--jobs" => options.jobs = number(value()?, "--jobs")?,
            "--png" => options.encoding = ImageEncoding::Png,
            "--cameras" => {
                let v = value()?;
                options.cameras = if v == "all" {
                    Vec::new()
                } else {
                    v.split(',').map(str::to_owned).collect()
                };
            }
            "--shard" => {
                let v = value()?;
                let (i, n) = v
                    .split_once('/')
                    .ok_or(format!("--shard {v}: expected i/n"))?;
                options.shard = (number(i.into(), "--shard")?, number(n.into(), "--shard")?);
            }
            "--splits" => {
                let v = value()?;
                let parts: Vec<usize> = v
                    .split('/')
                    .map(|p| p.parse())
                    .collect::<Result<_, _>>()
                    .map_err(|e| format!("--splits {v}: {e}"))?;
                options.splits = parts
                    .try_into()
                    .map_err(|_| format!("--splits {v}: expected train/val/test"))?;
            }
            "--robot-urdf" => robot_urdf = Some(value()?),
            "--random-cameras" => random_cameras = Some(number(value()?, "--random-cameras")?),
            "--config" => {
                options.scene = SceneConfig::from_toml_file(&PathBuf::from(value()?))
                    .map_err(|e| e.to_string())?
            }
            "-h" | "--help" => {
                println!("{}", usage());
                return Ok(ExitCode::SUCCESS);
            }
            other => return Err(format!("unknown argument {other}\n{}", usage())),
        }
    }
    if let Some(dir) = check {
        let dir = if dir.as_os_str().is_empty() {
            out.ok_or(format!(
                "--check needs a directory (--check DIR)\n{}",
                usage()
            ))?
        } else {
            dir
        };
        let problems = DemoStore::verify(&dir);
        for (_, problem) in &problems {
            println!("BAD {problem}"); // every problem names its file
        }
        let demos = DemoStore::completed(&dir).map(|d| d.len()).unwrap_or(0);
        println!(
            "{}: {demos} demo files, {} problem(s)",
            dir.display(),
            problems.len()
        );
        return Ok(if problems.is_empty() {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        });
    }
    options.out = out.ok_or(format!("--out is required\n{}", usage()))?;
    if let Some(count) = random_cameras {
        options.scene.random_cameras.count = count; // over the config's, whatever the order
    }
    let search = python_site_packages();
    let why = robot_choice(robot_urdf.as_deref(), &options.scene.robot, &search);
    options.scene.robot.urdf =
        resolve_robot_urdf(robot_urdf.as_deref(), &options.scene.robot, &search);
    let robot = robot_info(options.scene.robot.urdf.as_deref()).map_err(|e| e.to_string())?;
    println!(
        "robot: {} ({}; {why})",
        robot.name,
        robot.urdf.as_deref().unwrap_or("bundled low-poly Panda")
    );
    let report = generate(&options).map_err(|e| e.to_string())?;
    println!(
        "{}: wrote {} demos ({} already there), {} failed seeds retried, {} frames in {:.1} s \
         ({:.2} demos/s, {:.0} frames/s)",
        options.out.display(),
        report.written,
        report.skipped,
        report.failed_seeds.len(),
        report.frames,
        report.seconds,
        report.written as f64 / report.seconds,
        report.frames as f64 / report.seconds,
    );
    if !report.given_up.is_empty() {
        println!(
            "gave up on demo indexes {:?} after every seed failed",
            report.given_up
        );
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    clfd_sim::ensure_runtime_dir();
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("clfd-gen-demos: {e}");
            ExitCode::FAILURE
        }
    }
}
