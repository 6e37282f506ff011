//! Diagnostic for `[policy.model] entity_dropout`: on expert demonstrations, per task, the
//! visible entities at the policy's chunk-start ticks and their text relevance to the language
//! input (the larger of the cosines with the instruction and with the subtask prompt, as the
//! entity rows carry them), per category: how often seen, mean and range of the relevance.
//! A category is counted apart when the instruction names it (every word of it is a word of
//! the instruction): the task's own object, say, against the same category as a distractor.
//! A category is counted apart when the instruction names it (every word of it is a word of
//! the instruction): the task's own object, say, against the same category as a distractor.
//! Shows which categories a relevance threshold keeps and which it leaves to the dropout.
//!
//! `cargo run --release --example entity_relevance -- DEMOS TEXT_DIM [TASK...]` (no task: all;
//! TEXT_DIM as the policy's `[policy.model] text_dim`, 256 in the full preset)
use std::collections::BTreeMap;

use checkvla_policy::text::{dot, embed_cached};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 3,
        "usage: entity_relevance DEMOS TEXT_DIM [TASK...]"
    );
    let demos = checkvla::dataset::read_all(std::path::Path::new(&a[1]))?;
    let dim: usize = a[2].parse()?;
    let mut tasks: Vec<String> = a[3..].to_vec();
    if tasks.is_empty() {
        tasks = demos.iter().map(|d| d.task.clone()).collect();
        tasks.sort();
        tasks.dedup();
    }
    for task in &tasks {
        let mut per: BTreeMap<String, (usize, f64, f32, f32)> = BTreeMap::new();
        let (mut ticks, mut ents) = (0usize, 0usize);
        for d in demos.iter().filter(|d| &d.task == task) {
            for &t in &d.chunk_starts {
                let Some(o) = d.observations.get(t as usize) else {
                    continue;
                };
                ticks += 1;
                ents += o.entities.len();
                let (iv, sv) = (
                    embed_cached(&o.instruction, dim),
                    embed_cached(&o.subtask, dim),
                );
                let words: Vec<&str> = o.instruction.split_whitespace().collect();
                for e in &o.entities {
                    let c = embed_cached(&e.category, dim);
                    let r = dot(&c, &iv).max(dot(&c, &sv));
                    let named = e.category.split_whitespace().all(|w| words.contains(&w));
                    let key = format!("{}{}", e.category, if named { " (named)" } else { "" });
                    let s = per
                        .entry(key)
                        .or_insert((0, 0.0, f32::INFINITY, f32::NEG_INFINITY));
                    s.0 += 1;
                    s.1 += r as f64;
                    s.2 = s.2.min(r);
                    s.3 = s.3.max(r);
                }
            }
        }
        println!(
            "{task}: {ticks} chunk starts, {:.1} entities each",
            ents as f64 / ticks.max(1) as f64
        );
        for (cat, (n, sum, lo, hi)) in per {
            println!(
                "  {cat:28} seen {:5.1} %  relevance mean {:+.3} [{lo:+.3}, {hi:+.3}]",
                100.0 * n as f64 / ticks.max(1) as f64,
                sum / n as f64
            );
        }
    }
    Ok(())
}
