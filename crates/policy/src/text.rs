//! Fixed, deterministic instruction embedding: the stand-in for a VLM's language path.
//! Signed feature hashing of lower-cased word unigrams, word bigrams and character trigrams
//! (FNV-1a), L2-normalised. No learned weights, no vocabulary file: the same text gives the
//! same vector on every machine, and unseen compositions of known words land near their parts.

/// FNV-1a 64-bit.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

fn add(out: &mut [f32], key: &str, weight: f32) {
    let h = fnv1a(key.as_bytes());
    let idx = (h % out.len() as u64) as usize;
    let sign = if (h >> 63) & 1 == 1 { -1.0 } else { 1.0 };
    out[idx] += sign * weight;
}

/// Embed `text` into `dim` dimensions (unit L2 norm; all zeros for empty text).
pub fn embed(text: &str, dim: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; dim.max(1)];
    let lower = text.to_lowercase();
    let words: Vec<&str> = lower
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect();
    for w in &words {
        add(&mut out, &format!("w:{w}"), 1.0);
        let padded: Vec<char> = format!("^{w}$").chars().collect();
        for tri in padded.windows(3) {
            add(
                &mut out,
                &format!("c:{}", tri.iter().collect::<String>()),
                0.3,
            );
        }
    }
    for pair in words.windows(2) {
        add(&mut out, &format!("b:{} {}", pair[0], pair[1]), 0.7);
    }
    let norm = out.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        out.iter_mut().for_each(|x| *x /= norm);
    }
    out
}

/// Entries the per-thread memo of [`embed_cached`] holds before it starts over.
const CACHE_CAP: usize = 4096;

type Memo = std::collections::HashMap<usize, std::collections::HashMap<String, std::rc::Rc<[f32]>>>;

thread_local! {
    static CACHE: std::cell::RefCell<(usize, Memo)> = Default::default();
}

/// [`embed`] memoised per thread: the texts an encoder meets (instructions, subtask prompts,
/// category names) are few and repeat at every observation. Same values as `embed`.
pub fn embed_cached(text: &str, dim: usize) -> std::rc::Rc<[f32]> {
    CACHE.with(|c| {
        let (len, memo) = &mut *c.borrow_mut();
        if let Some(v) = memo.get(&dim).and_then(|m| m.get(text)) {
            return std::rc::Rc::clone(v);
        }
        if *len >= CACHE_CAP {
            memo.clear();
            *len = 0;
        }
        let v: std::rc::Rc<[f32]> = embed(text, dim).into();
        memo.entry(dim)
            .or_default()
            .insert(text.to_string(), std::rc::Rc::clone(&v));
        *len += 1;
        v
    })
}

/// Dot product; the cosine of two [`embed`] vectors (both unit or zero).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cos(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn embedding_is_deterministic_unit_norm_and_case_insensitive() {
        let a = embed("Open the top drawer", 64);
        assert_eq!(a, embed("open the top DRAWER", 64));
        assert!((cos(&a, &a) - 1.0).abs() < 1e-5);
        assert!(embed("", 16).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn the_memo_returns_what_embed_computes() {
        for t in ["open the drawer", "cup", "", "open the drawer"] {
            for d in [16, 64] {
                assert_eq!(&*embed_cached(t, d), &embed(t, d)[..]);
            }
        }
    }

    #[test]
    fn related_instructions_are_closer_than_unrelated_ones() {
        let a = embed(
            "pick the apple from the counter and place it in the sink",
            128,
        );
        let b = embed(
            "pick the apple from the counter and place it in the drawer",
            128,
        );
        let c = embed("press the microwave button", 128);
        assert!(cos(&a, &b) > cos(&a, &c) + 0.2);
    }
}
