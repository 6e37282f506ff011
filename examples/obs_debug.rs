//! Diagnostic: what the head camera sees at the start of an episode, and for every task region
//! why it is or is not visible (out of view, or the geom its ray hits first), and the same for
//! every articulation's handle and the geoms of its moving body.
//! `[PANELS=0] cargo run --release --example obs_debug -- TASK KITCHEN SEED`
use checkvla::kitchen::env::{EnvConfig, KitchenEnv};
use checkvla::mujoco::ObjKind;
use std::sync::Arc;

mod common;

fn main() -> anyhow::Result<()> {
    let (task, world, seed) = common::task_kitchen_seed()?;
    // PANELS=0: `[env] articulation_panel_probes = false`
    let cfg = EnvConfig {
        articulation_panel_probes: std::env::var("PANELS").map_or(true, |v| v != "0"),
        ..EnvConfig::default()
    };
    let env = KitchenEnv::new(Arc::clone(&world), &task, seed, cfg)?;
    let obs = env.observe();
    for e in &obs.entities {
        println!("seen {:<22} {:?} {:?}", e.category, e.seen, e.p_in_base);
    }
    let cam = env.head_camera();
    let m = &world.model;
    // the geom a ray hit first, its body and the distance
    let describe = |hit: Option<(f64, checkvla::mujoco::GeomId)>| {
        hit.map(|(h, g)| {
            format!(
                "{} (body {}) at {:.2}",
                m.name_of(ObjKind::Geom, g.0),
                m.name_of(ObjKind::Body, m.geom_body(g).0),
                h
            )
        })
        .unwrap_or_else(|| "nothing".into())
    };
    for r in &world.regions {
        let bp = env.data.xpos(r.body);
        let bm = env.data.xmat(r.body);
        let c = r.center_in_body;
        let p = [
            bp[0] + bm[0] * c[0] + bm[1] * c[1] + bm[2] * c[2],
            bp[1] + bm[3] * c[0] + bm[4] * c[1] + bm[5] * c[2],
            bp[2] + bm[6] * c[0] + bm[7] * c[1] + bm[8] * c[2],
        ];
        let proj = cam.project(&env.data, p);
        let (cp, _) = cam.pose(&env.data);
        let d = [p[0] - cp[0], p[1] - cp[1], p[2] - cp[2]];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let unit = [d[0] / dist, d[1] / dist, d[2] / dist];
        let hit = env.data.ray(cp, unit, None, None, true);
        println!(
            "region {:<28} body {:<24} dist {:.2} projected {} first hit {}",
            r.name,
            m.name_of(ObjKind::Body, r.body.0),
            dist,
            proj.is_some(),
            describe(hit)
        );
    }
    // the same for every articulation's handle (the observation's probe point for it)
    let (cp, _) = cam.pose(&env.data);
    for a in &world.articulations {
        let p = env.data.site_xpos(a.handle_site);
        let d = [p[0] - cp[0], p[1] - cp[1], p[2] - cp[2]];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let unit = [d[0] / dist, d[1] / dist, d[2] / dist];
        let hit = env
            .data
            .ray(cp, unit, cam.exclude_body, cam.geomgroup, true);
        println!(
            "handle {:<28} dist {:.2} projected {} first hit {}",
            a.name,
            dist,
            cam.project(&env.data, p).is_some(),
            describe(hit)
        );
        {
            let (c, ax) = cam.pose(&env.data);
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            let dot = |a: [f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
            println!(
                "  in camera frame (right, up, depth) {:.2} {:.2} {:.2}; in base {:?}",
                dot(ax[0]),
                dot(ax[1]),
                -dot(ax[2]),
                env.base_pose().apply_inverse(p)
            );
        }
        for g in (0..m.ngeom()).map(checkvla::mujoco::GeomId) {
            if m.geom_body(g) == a.body {
                let p = env.data.geom_xpos(g);
                println!(
                    "  geom {:<26} projected {} seen {}",
                    m.name_of(ObjKind::Geom, g.0),
                    cam.project(&env.data, p).is_some(),
                    cam.visible(&env.data, p, Some(a.body), 0.02)
                );
            }
        }
    }
    Ok(())
}
