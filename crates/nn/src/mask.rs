//! Attention masks over one sequence: which key j a query i may attend to.
//! Masks say nothing about batching; attention applies the same mask to every
//! sequence of a batch.

/// Which keys each query may attend to (`true` = allowed).
///
/// A query with no allowed key gets an all-zero attention output (this is how
/// an empty memory bank or a fully masked row behaves).
#[derive(Clone, Debug, PartialEq)]
pub enum Mask {
    /// Every query sees every key.
    None,
    /// Query i sees keys j ≤ i (index-aligned; meant for self-attention).
    Causal,
    /// Query i sees key j iff `k_block[j] <= q_block[i]`: tokens attend to
    /// every token of their own block and of earlier blocks.
    BlockCausal {
        q_block: Vec<usize>,
        k_block: Vec<usize>,
    },
    /// Arbitrary mask, row-major: `allowed[i * tk + j]`.
    Custom {
        tq: usize,
        tk: usize,
        allowed: Vec<bool>,
    },
}

impl Mask {
    /// Block-causal self-attention mask from the block index of each token
    /// (non-decreasing in practice, e.g. `[0, 0, 0, 1, 1, 1, 2, ...]`).
    pub fn block_causal(blocks: Vec<usize>) -> Self {
        Mask::BlockCausal {
            q_block: blocks.clone(),
            k_block: blocks,
        }
    }

    /// Block-causal self-attention mask for `t` tokens in consecutive blocks of `block_len`.
    pub fn block_causal_uniform(t: usize, block_len: usize) -> Self {
        assert!(block_len > 0, "block length must be positive");
        Self::block_causal((0..t).map(|i| i / block_len).collect())
    }

    /// Arbitrary mask from a predicate `allowed(i, j)` over `tq` queries and `tk` keys.
    pub fn from_fn(tq: usize, tk: usize, allowed: impl Fn(usize, usize) -> bool) -> Self {
        let mut v = Vec::with_capacity(tq * tk);
        for i in 0..tq {
            for j in 0..tk {
                v.push(allowed(i, j));
            }
        }
        Mask::Custom { tq, tk, allowed: v }
    }

    /// Whether query `i` may attend to key `j`.
    #[inline]
    pub fn allowed(&self, i: usize, j: usize) -> bool {
        match self {
            Mask::None => true,
            Mask::Causal => j <= i,
            Mask::BlockCausal { q_block, k_block } => k_block[j] <= q_block[i],
            Mask::Custom { tk, allowed, .. } => allowed[i * tk + j],
        }
    }

    /// Panics unless the mask fits `tq` queries and `tk` keys.
    #[track_caller]
    pub fn check(&self, tq: usize, tk: usize) {
        match self {
            Mask::None => {}
            Mask::Causal => assert_eq!(tq, tk, "causal mask needs as many queries as keys"),
            Mask::BlockCausal { q_block, k_block } => {
                assert_eq!(q_block.len(), tq, "block-causal mask: query blocks");
                assert_eq!(k_block.len(), tk, "block-causal mask: key blocks");
            }
            Mask::Custom {
                tq: mq,
                tk: mk,
                allowed,
            } => {
                assert_eq!((*mq, *mk), (tq, tk), "custom mask shape");
                assert_eq!(allowed.len(), tq * tk, "custom mask length");
            }
        }
    }
}
