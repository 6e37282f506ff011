//! Test suite of checkvla-nn, one module per source file. Every layer's
//! backward is checked against central finite differences in f64.

mod activations;
mod adaln;
mod adamw;
mod attention;
mod block;
mod checkpoint;
mod common;
mod embedding;
mod gated_cross_attn;
mod layernorm;
mod linear;
mod loss;
mod params;
mod scalar;
mod training;
