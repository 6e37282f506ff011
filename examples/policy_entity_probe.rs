//! Diagnostic: does a policy read its entity tokens? For the first observation of each
//! demonstration of TASK, the net mobility command of the sampled chunk's first 25 ticks
//! (forward, lateral, yaw; averaged over 8 shared noise draws) with the observation as
//! recorded, with every entity mirrored left-right (y → −y, yaw → −yaw), and with no
//! entities, next to the expert's.
//! `cargo run --release --example policy_entity_probe -- ASSETS_DIR DEMOS_DIR TASK [N]`
use checkvla::experiments::assets::AssetPaths;
use checkvla_obs::Observation;
use checkvla_policy::{BankTokens, CheckVlaPolicy, ChunkRequest, PolicyRuntimeConfig};
use rand::SeedableRng;

const TICKS: usize = 25;
const DRAWS: u64 = 8;

fn net(pol: &mut CheckVlaPolicy, obs: &Observation) -> anyhow::Result<[f64; 3]> {
    let m = pol.config().action_dim;
    let mut s = [0.0f64; 3];
    for k in 0..DRAWS {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k);
        let c = pol.sample(
            obs,
            &BankTokens::empty(),
            &ChunkRequest::unguided(10),
            0,
            &mut rng,
        )?;
        for h in 0..TICKS {
            for (ch, v) in s.iter_mut().enumerate() {
                *v += c.actions[h * m + ch] as f64 / DRAWS as f64;
            }
        }
    }
    Ok(s)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(a[1].as_ref()))?;
    let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), &a[3])?;
    let n: usize = a.get(4).map_or(Ok(12), |s| s.parse())?;
    let mut pol = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let f = |v: [f64; 3]| format!("{:6.1} {:6.1} {:6.1}", v[0], v[1], v[2]);
    println!(
        "{:>8} | {:^20} | {:^20} | {:^20} | {:^20} | {:^20}",
        "kitchen", "expert", "policy", "mirrored", "no entities", "named only"
    );
    let (mut agree, mut flips, mut named_agree, mut total) = (0, 0, 0, 0);
    for d in demos.iter().take(n) {
        let obs = &d.observations[0];
        let mut e = [0.0f64; 3];
        for act in d.actions.iter().take(TICKS) {
            for (ch, v) in e.iter_mut().enumerate() {
                *v += act[ch] as f64;
            }
        }
        let p = net(&mut pol, obs)?;
        let mut mirrored = obs.clone();
        for en in &mut mirrored.entities {
            en.p_in_base[1] = -en.p_in_base[1];
            en.yaw_in_base = -en.yaw_in_base;
        }
        let pm = net(&mut pol, &mirrored)?;
        let mut bare = obs.clone();
        bare.entities.clear();
        let pb = net(&mut pol, &bare)?;
        // only the entities named by the subtask prompt (a category that occurs in it)
        let mut named = obs.clone();
        named
            .entities
            .retain(|e| obs.subtask.contains(e.category.as_str()));
        let pn = net(&mut pol, &named)?;
        println!(
            "{:>8} | {} | {} | {} | {} | {} ({})",
            d.kitchen_seed,
            f(e),
            f(p),
            f(pm),
            f(pb),
            f(pn),
            named.entities.len()
        );
        if e[2].abs() > 3.0 {
            total += 1;
            agree += (e[2].signum() == p[2].signum()) as usize;
            // a policy that reads the scene turns the other way in the mirrored one
            flips += (pm[2].signum() != p[2].signum()) as usize;
            named_agree += (e[2].signum() == pn[2].signum()) as usize;
        }
    }
    println!(
        "turning demos {total}: the policy turns the expert's way in {agree} ({named_agree} with the named entities only); the mirrored scene flips its turn in {flips}"
    );
    Ok(())
}
