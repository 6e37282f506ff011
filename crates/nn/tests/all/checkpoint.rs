use crate::common::*;
use checkvla_nn::{
    content_hash, load_safetensors, load_safetensors_bytes, save_safetensors, to_safetensors_bytes,
    BlockConfig, CheckpointError, Init, ParamStore, TransformerBlock,
};
use std::collections::BTreeMap;

fn model(seed: u64) -> ParamStore<f32> {
    let mut s = ParamStore::<f32>::new();
    let cfg = BlockConfig {
        d_model: 8,
        n_heads: 2,
        d_ff: 16,
        cond_dim: Some(4),
    };
    TransformerBlock::new(&mut s, "policy.block0", cfg);
    s.init(&mut rng(seed));
    // AdaLN starts at zero; make every tensor non-trivial.
    let mut r = rng(seed + 1);
    let noise = randv(&mut r, s.n_params(), 1.0);
    for (v, n) in s.values_mut().iter_mut().zip(noise) {
        *v += n as f32;
    }
    s
}

/// A hand-built safetensors file with one tensor of any dtype.
fn one_tensor_file(name: &str, dtype: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let mut h = format!(
        "{{\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":{shape:?},\"data_offsets\":[0,{}]}}}}",
        data.len()
    );
    while h.len() % 8 != 0 {
        h.push(' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(data);
    out
}

#[test]
fn safetensors_round_trip_is_bit_exact_and_the_hash_names_the_file() {
    let src = model(1);
    let mut meta = BTreeMap::new();
    meta.insert("model".to_string(), "policy".to_string());
    let dir = std::env::temp_dir().join(format!("checkvla-nn-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("roundtrip.safetensors");
    let hash = save_safetensors(&src, &path, &meta).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(hash, content_hash(&bytes));
    assert!(hash.starts_with("sha256:") && hash.len() == 7 + 64);
    assert_eq!(
        bytes,
        to_safetensors_bytes(&src, &meta),
        "saving is deterministic"
    );

    let mut dst = model(2);
    assert_ne!(dst.values(), src.values());
    let loaded = load_safetensors(&mut dst, &path).unwrap();
    assert_eq!(loaded.hash, hash);
    assert_eq!(loaded.metadata["model"], "policy");
    assert_eq!(loaded.metadata["format"], checkvla_nn::checkpoint::FORMAT);
    let bits = |s: &ParamStore<f32>| s.values().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&dst), bits(&src));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn two_dimensional_tensors_are_row_major_on_disk() {
    let mut s = ParamStore::<f32>::new();
    let id = s.add("m", &[2, 3], Init::Zeros, true);
    // Column-major in memory: (i, j) at j * 2 + i; value 10 i + j.
    for j in 0..3 {
        for i in 0..2 {
            s.value_mut(id)[j * 2 + i] = (10 * i + j) as f32;
        }
    }
    let bytes = to_safetensors_bytes(&s, &BTreeMap::new());
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let data: Vec<f32> = bytes[8 + n..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(data, vec![0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
}

#[test]
fn loading_refuses_a_wrong_shape_and_names_the_tensor_and_both_shapes() {
    let mut a = ParamStore::<f32>::new();
    a.add("policy.block0.attn.wq", &[64, 64], Init::Zeros, true);
    let bytes = to_safetensors_bytes(&a, &BTreeMap::new());
    let mut b = ParamStore::<f32>::new();
    b.add("policy.block0.attn.wq", &[64, 96], Init::Ones, true);
    b.init(&mut rng(0));
    let err = load_safetensors_bytes(&mut b, &bytes).unwrap_err();
    assert!(matches!(err, CheckpointError::ShapeMismatch { .. }));
    assert_eq!(
        err.to_string(),
        "tensor `policy.block0.attn.wq` has shape [64, 64] in checkpoint, expected [64, 96]"
    );
    assert!(
        b.values().iter().all(|&v| v == 1.0),
        "a refused load leaves the store unchanged"
    );
}

#[test]
fn loading_refuses_a_missing_tensor_and_an_unexpected_tensor() {
    let mut small = ParamStore::<f32>::new();
    small.add("enc.w", &[2, 2], Init::Zeros, true);
    let mut big = ParamStore::<f32>::new();
    big.add("enc.w", &[2, 2], Init::Zeros, true);
    big.add("enc.b", &[2], Init::Zeros, false);

    let err = load_safetensors_bytes(&mut big, &to_safetensors_bytes(&small, &BTreeMap::new()))
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "tensor `enc.b` (shape [2]) is missing from the checkpoint"
    );

    let err = load_safetensors_bytes(&mut small, &to_safetensors_bytes(&big, &BTreeMap::new()))
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "tensor `enc.b` (shape [2]) in checkpoint is not part of the model"
    );
}

#[test]
fn loading_refuses_other_dtypes_and_converts_f64() {
    let mut s = ParamStore::<f32>::new();
    s.add("w", &[2], Init::Zeros, true);
    let bf16 = one_tensor_file("w", "BF16", &[2], &[0, 0, 0, 0]);
    let err = load_safetensors_bytes(&mut s, &bf16).unwrap_err();
    assert_eq!(
        err.to_string(),
        "tensor `w` has dtype BF16 in checkpoint, expected F32 or F64"
    );

    let data: Vec<u8> = [1.5f64, -0.25]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let f64_file = one_tensor_file("w", "F64", &[2], &data);
    load_safetensors_bytes(&mut s, &f64_file).unwrap();
    assert_eq!(s.values(), &[1.5, -0.25]);

    // An f64 store reads the f32 file written from an f32 store exactly.
    let mut d = ParamStore::<f64>::new();
    d.add("w", &[2], Init::Zeros, true);
    load_safetensors_bytes(&mut d, &to_safetensors_bytes(&s, &BTreeMap::new())).unwrap();
    assert_eq!(d.values(), &[1.5, -0.25]);
}

#[test]
fn loading_refuses_truncated_or_garbled_files() {
    let mut s = model(3);
    let bytes = to_safetensors_bytes(&s, &BTreeMap::new());
    for bad in [
        &bytes[..4],
        &bytes[..bytes.len() - 4],
        b"\x04\0\0\0\0\0\0\0nope".as_slice(),
    ] {
        let err = load_safetensors_bytes(&mut s, bad).unwrap_err();
        assert!(matches!(err, CheckpointError::Format(_)), "{err}");
    }
    let err = load_safetensors(&mut s, "/nonexistent/dir/x.safetensors").unwrap_err();
    assert!(err.to_string().contains("/nonexistent/dir/x.safetensors"));
}
