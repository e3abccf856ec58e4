//! Times nearest neighbours and cosine similarity on every kernel path this CPU supports.
//!
//! `cargo run --release -p clfd-metrics --example kernel_bench -- [L ...]` (default 1000 10000),
//! D = 32; prints the best of several runs and GFLOP/s (2 L^2 D flops per call).

use std::time::Instant;

use clfd_metrics::{cosine_similarity_with, nearest_neighbours_with, Embeddings, Isa};

fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
    (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn best_of(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let lengths: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("lengths are integers"))
        .collect();
    let lengths = if lengths.is_empty() {
        vec![1000, 10000]
    } else {
        lengths
    };
    let dim = 32;
    println!(
        "{:>6} {:>9} {:>12} {:>9} {:>12} {:>9}",
        "L", "path", "nearest ms", "GFLOP/s", "cosine ms", "GFLOP/s"
    );
    for len in lengths {
        let (a, b) = (pseudo_random(len * dim, 1), pseudo_random(len * dim, 2));
        let ea = Embeddings::new("a", &a, len, dim).unwrap();
        let eb = Embeddings::new("b", &b, len, dim).unwrap();
        let flops = 2.0 * (len * len * dim) as f64;
        let runs = if len > 5000 { 5 } else { 50 };
        for isa in Isa::supported() {
            let tn = best_of(runs, || {
                nearest_neighbours_with(isa, &ea, &eb).unwrap();
            });
            let tc = best_of(runs, || {
                cosine_similarity_with(isa, &ea, &eb).unwrap();
            });
            println!(
                "{len:>6} {:>9} {:>12.3} {:>9.1} {:>12.3} {:>9.1}",
                isa.name(),
                tn * 1e3,
                flops / tn / 1e9,
                tc * 1e3,
                flops / tc / 1e9
            );
        }
    }
}
