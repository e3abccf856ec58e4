//! The Panda pick-and-place world, its scripted demonstrator and the headless renderer.
//!
//! Not built yet: see the world and renderer issues.
