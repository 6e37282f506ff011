//! Linear layer `out = W inp + b` on features × tokens activations.
//! Forward/backward only; the weights live in the [`ParamStore`] and this
//! struct holds their ids.

use crate::buf::{col, col_mut, gemm};
use crate::{Grads, Init, ParamId, ParamStore, Params, Scalar};
use faer::prelude::ReborrowMut;
use faer::{Accum, MatMut, MatRef};

/// `out = W inp + b` with `W: (d_out, d_in)`, `b: (d_out)`.
#[derive(Clone, Debug)]
pub struct Linear {
    pub d_in: usize,
    pub d_out: usize,
    pub weight: ParamId,       // (d_out, d_in)
    pub bias: Option<ParamId>, // (d_out)
}

impl Linear {
    /// Registers `{name}.weight` (Xavier-uniform, decayed) and, if `bias`,
    /// `{name}.bias` (zeros, not decayed).
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
    ) -> Self {
        let init = Init::XavierUniform {
            fan_in: d_in,
            fan_out: d_out,
            gain: 1.0,
        };
        Self::with_init(store, name, d_in, d_out, bias, init, Init::Zeros)
    }

    /// Like [`Linear::new`] with explicit initialisers (e.g. zeros for AdaLN
    /// modulation, a constant bias of -4 for a closed gate).
    pub fn with_init<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
        weight_init: Init,
        bias_init: Init,
    ) -> Self {
        let weight = store.add(&format!("{name}.weight"), &[d_out, d_in], weight_init, true);
        let bias = bias.then(|| store.add(&format!("{name}.bias"), &[d_out], bias_init, false));
        Self {
            d_in,
            d_out,
            weight,
            bias,
        }
    }

    /// `out = W inp + b`.
    ///
    /// out: (d_out, N), inp: (d_in, N)
    #[track_caller]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        mut out: MatMut<'_, T>,
        inp: MatRef<'_, T>,
    ) {
        assert_eq!(inp.nrows(), self.d_in, "linear input rows");
        assert_eq!(out.nrows(), self.d_out, "linear output rows");
        assert_eq!(out.ncols(), inp.ncols(), "linear token count");
        gemm(
            out.rb_mut(),
            Accum::Replace,
            p.mat(self.weight),
            inp,
            T::ONE,
        );
        if let Some(b) = self.bias {
            let b = p.slice(b);
            for j in 0..out.ncols() {
                for (o, b) in col_mut(&mut out, j).iter_mut().zip(b) {
                    *o += *b;
                }
            }
        }
    }

    /// Accumulates `dW += dout inpᵀ`, `db += Σ_tokens dout`, and `dinp += Wᵀ dout` if given.
    ///
    /// dinp: (d_in, N), dout: (d_out, N), inp: (d_in, N)
    #[track_caller]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        dinp: Option<MatMut<'_, T>>,
        dout: MatRef<'_, T>,
        inp: MatRef<'_, T>,
    ) {
        assert_eq!(dout.nrows(), self.d_out, "linear dout rows");
        assert_eq!(inp.nrows(), self.d_in, "linear input rows");
        assert_eq!(dout.ncols(), inp.ncols(), "linear token count");
        gemm(
            g.mat_mut(self.weight),
            Accum::Add,
            dout,
            inp.transpose(),
            T::ONE,
        );
        if let Some(b) = self.bias {
            let db = g.slice_mut(b);
            for j in 0..dout.ncols() {
                for (d, o) in db.iter_mut().zip(col(dout, j)) {
                    *d += *o;
                }
            }
        }
        if let Some(dinp) = dinp {
            assert_eq!(dinp.shape(), inp.shape(), "linear dinp shape");
            gemm(
                dinp,
                Accum::Add,
                p.mat(self.weight).transpose(),
                dout,
                T::ONE,
            );
        }
    }
}
