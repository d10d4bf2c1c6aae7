//! Generates a synthetic workspace: `cargo run --release --example synth_demo -- OUT [SUBJECTS
//! [WIDTH HEIGHT [DENSE_POINTS [FAIL_EVERY]]]]` (defaults: `SynthOptions::default()`).

use std::time::Instant;

use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::NoProgress;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = args.first().map_or("synth-demo", String::as_str);
    let mut options = SynthOptions::default();
    let num = |i: usize| args.get(i).map(|s| s.parse::<usize>()).transpose();
    if let Some(n) = num(1)? {
        options.subjects = n;
    }
    if let (Some(w), Some(h)) = (num(2)?, num(3)?) {
        options.width = w as u32;
        options.height = h as u32;
    }
    if let Some(n) = num(4)? {
        options.dense_points = n;
    }
    if let Some(n) = num(5)? {
        options.fail_every = n;
    }
    let start = Instant::now();
    let summary = generate_workspace(out.as_ref(), &options, &NoProgress)?;
    println!(
        "{options:?}\ngenerated in {:.2?} ({} threads)",
        start.elapsed(),
        rayon::current_num_threads()
    );
    for s in &summary.subjects {
        println!(
            "{} {:?} frontal {} dense {} failed {:?}",
            s.id, s.split, s.frontal, s.dense_points, s.failure
        );
    }
    Ok(())
}
