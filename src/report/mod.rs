//! The report layer: PNG plots (`plot`, with its built-in bitmap `font`) and markdown tables
//! (`tables`). It renders numbers computed elsewhere (experiments, `checkvla_stats`); it runs
//! no episodes and computes no statistics of its own.

pub mod font;
pub mod plot;
pub mod tables;
