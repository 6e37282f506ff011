//! Diagnostic: the opening range of every door over the first N kitchen seeds, with the ones
//! that the room walls limit. `cargo run --release --example door_ranges -- N`
use checkvla::kitchen::layout::{generate_spec, ArticulationKind};

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(500);
    let (mut doors, mut limited) = (0, 0);
    let mut lows = Vec::new();
    for seed in 0..n {
        let spec = generate_spec(seed);
        for a in spec.stations.iter().flat_map(|s| s.articulations.iter()) {
            if a.kind != ArticulationKind::Door {
                continue;
            }
            doors += 1;
            let full = if a.name.starts_with("microwave") {
                1.9
            } else {
                1.75
            };
            if a.range[1] < full {
                limited += 1;
                lows.push(a.range[1]);
                println!("kitchen {seed} {} open limit {:.3} rad", a.name, a.range[1]);
            }
        }
    }
    lows.sort_by(f64::total_cmp);
    println!(
        "{limited} of {doors} doors limited by the walls; lowest limits {:?}",
        &lows[..lows.len().min(5)]
    );
}
