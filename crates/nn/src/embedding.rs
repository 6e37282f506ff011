//! Token embedding: a lookup table with one column per vocabulary entry.
//! It does not tokenise; ids come from the caller.

use crate::buf::{col, col_mut};
use crate::{Grads, Init, ParamId, ParamStore, Params, Scalar};
use faer::{MatMut, MatRef};

/// `out[:, j] = table[:, ids[j]]`.
#[derive(Clone, Debug)]
pub struct Embedding {
    pub vocab: usize,
    pub dim: usize,
    pub table: ParamId, // (dim, vocab)
}

impl Embedding {
    /// Registers `{name}.weight` of shape (dim, vocab), Normal(0, 0.02), not decayed.
    pub fn new<T: Scalar>(store: &mut ParamStore<T>, name: &str, vocab: usize, dim: usize) -> Self {
        let table = store.add(
            &format!("{name}.weight"),
            &[dim, vocab],
            Init::Normal { std: 0.02 },
            false,
        );
        Self { vocab, dim, table }
    }

    /// out: (dim, N), ids: (N)
    #[track_caller]
    pub fn forward<T: Scalar>(&self, p: &Params<'_, T>, mut out: MatMut<'_, T>, ids: &[usize]) {
        assert_eq!(out.shape(), (self.dim, ids.len()), "embedding output shape");
        let table = p.mat(self.table);
        for (j, &id) in ids.iter().enumerate() {
            assert!(
                id < self.vocab,
                "token id {id} out of vocabulary of {}",
                self.vocab
            );
            col_mut(&mut out, j).copy_from_slice(col(table, id));
        }
    }

    /// `dtable[:, ids[j]] += dout[:, j]`.
    ///
    /// dout: (dim, N), ids: (N)
    #[track_caller]
    pub fn backward<T: Scalar>(&self, g: &mut Grads<'_, T>, dout: MatRef<'_, T>, ids: &[usize]) {
        assert_eq!(dout.shape(), (self.dim, ids.len()), "embedding dout shape");
        let mut dtable = g.mat_mut(self.table);
        for (j, &id) in ids.iter().enumerate() {
            let dt = col_mut(&mut dtable, id);
            for (d, s) in dt.iter_mut().zip(col(dout, j)) {
                *d += *s;
            }
        }
    }
}
