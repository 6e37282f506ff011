//! One decoupled-expert layer ("policy block"): the mobility and manipulation experts each keep
//! their own gated AdaLN (on flow time u), Q/K/V/output projections and FFN, and meet only in
//! one joint attention whose keys/values are [prefix; mobility; manipulation]. Prefix K/V are
//! inputs (computed once per invocation by the prefix side); prefix tokens never query here.

use checkvla_nn::{
    attention_backward, attention_forward, gelu_backward, gelu_forward, AdaLn, AdaLnActs, AttnDims,
    Buf, Grads, Linear, Mask, ParamStore, Params, Scalar,
};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{MatMut, MatRef};

use crate::util::{add_assign, copy, fill_zero, gated_branch_backward, gated_residual};

/// Number of experts (mobility, manipulation).
pub const N_EXPERTS: usize = 2;

/// One expert's private weights in one layer.
#[derive(Clone, Debug)]
pub struct ExpertSide {
    pub norm1: AdaLn, // gated, cond (C) -> [shift; scale; gate] (3C)
    pub wq: Linear,   // (C, C)
    pub wk: Linear,   // (C, C)
    pub wv: Linear,   // (C, C)
    pub wo: Linear,   // (C, C)
    pub norm2: AdaLn, // gated
    pub fc1: Linear,  // (F, C)
    pub fc2: Linear,  // (C, F)
}

/// Both experts' weights in one layer, joined by one attention.
#[derive(Clone, Debug)]
pub struct JointBlock {
    pub d_model: usize,
    pub n_heads: usize,
    pub d_ff: usize,
    pub sides: [ExpertSide; N_EXPERTS],
}

/// Token layout of the joint action sequence: expert e owns columns `[off[e], off[e] + len[e])`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExpertSplit {
    pub len: [usize; N_EXPERTS],
}

impl ExpertSplit {
    pub fn total(&self) -> usize {
        self.len.iter().sum()
    }
    pub fn off(&self, e: usize) -> usize {
        self.len[..e].iter().sum()
    }
}

/// Per-expert forward caches and backward scratch.
#[derive(Clone, Debug)]
pub struct SideActs<T> {
    pub ada1: AdaLnActs<T>,
    pub ada2: AdaLnActs<T>,
    pub n1: Buf<T>,     // (C, T_e) AdaLN₁ output
    pub a: Buf<T>,      // (C, T_e) attention output after W_o
    pub h: Buf<T>,      // (C, T_e) residual after attention
    pub n2: Buf<T>,     // (C, T_e) AdaLN₂ output
    pub f1: Buf<T>,     // (F, T_e) fc1 output
    pub f1g: Buf<T>,    // (F, T_e) GELU(f1)
    pub f2: Buf<T>,     // (C, T_e) fc2 output
    pub dn1: Buf<T>,    // (C, T_e) scratch
    pub da: Buf<T>,     // (C, T_e) scratch
    pub dh: Buf<T>,     // (C, T_e) scratch
    pub dn2: Buf<T>,    // (C, T_e) scratch
    pub df1: Buf<T>,    // (F, T_e) scratch
    pub df1g: Buf<T>,   // (F, T_e) scratch
    pub df2: Buf<T>,    // (C, T_e) scratch
    pub dgate1: Buf<T>, // (C, 1) scratch
    pub dgate2: Buf<T>, // (C, 1) scratch
}

/// Caches of one [`JointBlock`] call.
#[derive(Clone, Debug)]
pub struct JointActs<T> {
    pub sides: [SideActs<T>; N_EXPERTS],
    pub q: Buf<T>,     // (C, Ta) queries of both experts
    pub k: Buf<T>,     // (C, Tp + Ta) [prefix; mobility; manipulation] keys
    pub v: Buf<T>,     // (C, Tp + Ta) values
    pub att: Buf<T>,   // (C, Ta) attention output before W_o
    pub probs: Buf<T>, // (H, Tk, Ta)
    pub dq: Buf<T>,    // (C, Ta) scratch
    pub dk: Buf<T>,    // (C, Tk) scratch
    pub dv: Buf<T>,    // (C, Tk) scratch
    pub datt: Buf<T>,  // (C, Ta) scratch
    pub dprob: Buf<T>, // (Tk, Ta) scratch
    dims: Option<(AttnDims, usize)>,
    /// Set-major copies for batched attention (see [`JointBlock::acts_batch`]).
    gather: Option<SetGather<T>>,
}

/// Set-major queries, keys, values and attention output of a batched forward.
#[derive(Clone, Debug)]
pub struct SetGather<T> {
    batch: usize,
    q: Buf<T>,   // (C, B Ta)
    k: Buf<T>,   // (C, B (Tp + Ta))
    v: Buf<T>,   // (C, B (Tp + Ta))
    att: Buf<T>, // (C, B Ta)
}

impl JointBlock {
    /// Registers `{name}.{mob|man}.{norm1,wq,wk,wv,wo,norm2,fc1,fc2}.*`.
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        name: &str,
        d_model: usize,
        n_heads: usize,
        d_ff: usize,
    ) -> Self {
        let c = d_model;
        let side = |store: &mut ParamStore<T>, e: &str| {
            let n = format!("{name}.{e}");
            ExpertSide {
                norm1: AdaLn::new(store, &format!("{n}.norm1"), c, c, true),
                wq: Linear::new(store, &format!("{n}.wq"), c, c, true),
                wk: Linear::new(store, &format!("{n}.wk"), c, c, true),
                wv: Linear::new(store, &format!("{n}.wv"), c, c, true),
                wo: Linear::new(store, &format!("{n}.wo"), c, c, true),
                norm2: AdaLn::new(store, &format!("{n}.norm2"), c, c, true),
                fc1: Linear::new(store, &format!("{n}.fc1"), c, d_ff, true),
                fc2: Linear::new(store, &format!("{n}.fc2"), d_ff, c, true),
            }
        };
        let mob = side(store, "mob");
        let man = side(store, "man");
        Self {
            d_model,
            n_heads,
            d_ff,
            sides: [mob, man],
        }
    }

    /// Caches for up to `max_tp` prefix tokens and the given expert token counts.
    pub fn acts<T: Scalar>(&self, split: ExpertSplit, max_tp: usize) -> JointActs<T> {
        let (c, f) = (self.d_model, self.d_ff);
        let ta = split.total();
        let tk = max_tp + ta;
        let side = |te: usize| SideActs {
            ada1: self.sides[0].norm1.acts(te, 1),
            ada2: self.sides[0].norm2.acts(te, 1),
            n1: Buf::new(c * te),
            a: Buf::new(c * te),
            h: Buf::new(c * te),
            n2: Buf::new(c * te),
            f1: Buf::new(f * te),
            f1g: Buf::new(f * te),
            f2: Buf::new(c * te),
            dn1: Buf::new(c * te),
            da: Buf::new(c * te),
            dh: Buf::new(c * te),
            dn2: Buf::new(c * te),
            df1: Buf::new(f * te),
            df1g: Buf::new(f * te),
            df2: Buf::new(c * te),
            dgate1: Buf::new(c),
            dgate2: Buf::new(c),
        };
        JointActs {
            sides: [side(split.len[0]), side(split.len[1])],
            q: Buf::new(c * ta),
            k: Buf::new(c * tk),
            v: Buf::new(c * tk),
            att: Buf::new(c * ta),
            probs: Buf::new(self.n_heads * tk * ta),
            dq: Buf::new(c * ta),
            dk: Buf::new(c * tk),
            dv: Buf::new(c * tk),
            datt: Buf::new(c * ta),
            dprob: Buf::new(tk * ta),
            dims: None,
            gather: None,
        }
    }

    /// Caches for [`Self::forward_premodulated`] over `batch` token sets of `one`'s split
    /// each, with up to `max_tp` prefix tokens (inference: backward scratch is not sized for
    /// the batch).
    pub fn acts_batch<T: Scalar>(
        &self,
        one: ExpertSplit,
        max_tp: usize,
        batch: usize,
    ) -> JointActs<T> {
        let split = ExpertSplit {
            len: one.len.map(|l| l * batch),
        };
        let mut a = self.acts(split, max_tp);
        if batch > 1 {
            let c = self.d_model;
            let (ta1, tk1) = (one.total(), max_tp + one.total());
            a.probs = Buf::new(self.n_heads * batch * tk1 * ta1);
            a.gather = Some(SetGather {
                batch,
                q: Buf::new(c * batch * ta1),
                k: Buf::new(c * batch * tk1),
                v: Buf::new(c * batch * tk1),
                att: Buf::new(c * batch * ta1),
            });
        }
        a
    }

    /// out: (C, Ta), x: (C, Ta) expert tokens laid out by `split`, cond: (C, 2) one flow-time
    /// conditioning column per expert, kp/vp: (C, Tp) the prefix keys/values of this layer.
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut JointActs<T>,
        out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        cond: MatRef<'_, T>,
        kp: MatRef<'_, T>,
        vp: MatRef<'_, T>,
        split: ExpertSplit,
    ) {
        self.modulate(p, acts, cond);
        self.forward_premodulated(p, acts, out, x, kp, vp, split, 1);
    }

    /// Both experts' AdaLN modulations from `cond` (C, 2) into `acts` (the part of
    /// [`Self::forward`] that depends on the flow time only).
    pub fn modulate<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut JointActs<T>,
        cond: MatRef<'_, T>,
    ) {
        for e in 0..N_EXPERTS {
            let (w, sa) = (&self.sides[e], &mut acts.sides[e]);
            let ce = cond.subcols(e, 1);
            w.norm1.modulate(p, &mut sa.ada1, ce);
            w.norm2.modulate(p, &mut sa.ada2, ce);
        }
    }

    /// The modulation buffers [`Self::modulate`] fills, in a fixed order (for a cache).
    pub fn modulations_mut<'a, T: Scalar>(
        &self,
        acts: &'a mut JointActs<T>,
    ) -> impl Iterator<Item = &'a mut [T]> + 'a {
        let [s0, s1] = &mut acts.sides;
        let (a, b) = (&self.sides[0], &self.sides[1]);
        [
            a.norm1.modulation_mut(&mut s0.ada1, 1),
            a.norm2.modulation_mut(&mut s0.ada2, 1),
            b.norm1.modulation_mut(&mut s1.ada1, 1),
            b.norm2.modulation_mut(&mut s1.ada2, 1),
        ]
        .into_iter()
    }

    /// [`Self::forward`] with the modulations already in `acts` ([`Self::modulate`]).
    ///
    /// With `batch` B > 1 (inference only: no backward), `x` holds B independent token sets
    /// that share the prefix and the flow time: `split` is B times one set's split, and each
    /// expert's columns hold the sets one after another (set b of expert e at
    /// `split.off(e) + b * split.len[e] / B`). Every layer but attention acts column by
    /// column, so it runs over all sets at once; attention runs per set, over the prefix and
    /// that set's tokens only (`acts` from [`Self::acts_batch`] with the same B).
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub fn forward_premodulated<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        acts: &mut JointActs<T>,
        mut out: MatMut<'_, T>,
        x: MatRef<'_, T>,
        kp: MatRef<'_, T>,
        vp: MatRef<'_, T>,
        split: ExpertSplit,
        batch: usize,
    ) {
        let (c, f) = (self.d_model, self.d_ff);
        let ta = split.total();
        let tp = kp.ncols();
        let tk = tp + ta;
        assert_eq!(x.shape(), (c, ta), "joint block input shape");
        assert!(
            batch >= 1 && split.len.iter().all(|l| l % batch == 0),
            "joint block: {split:?} does not hold {batch} token sets"
        );
        let JointActs {
            sides,
            q,
            k,
            v,
            att,
            probs,
            dims,
            gather,
            ..
        } = acts;
        let mut qm = q.mat_mut(c, ta);
        let mut km = k.mat_mut(c, tk);
        let mut vm = v.mat_mut(c, tk);
        copy(km.rb_mut().subcols_mut(0, tp), kp);
        copy(vm.rb_mut().subcols_mut(0, tp), vp);
        for e in 0..N_EXPERTS {
            let (off, te) = (split.off(e), split.len[e]);
            let (w, sa) = (&self.sides[e], &mut sides[e]);
            let xe = x.subcols(off, te);
            w.norm1.apply(&mut sa.ada1, sa.n1.mat_mut(c, te), xe, 1);
            let n1 = sa.n1.mat(c, te);
            w.wq.forward(p, qm.rb_mut().subcols_mut(off, te), n1);
            w.wk.forward(p, km.rb_mut().subcols_mut(tp + off, te), n1);
            w.wv.forward(p, vm.rb_mut().subcols_mut(tp + off, te), n1);
        }
        if batch == 1 {
            let d = AttnDims {
                n_heads: self.n_heads,
                n_seq: 1,
                tq: ta,
                tk,
            };
            *dims = Some((d, tp));
            attention_forward(
                att.mat_mut(c, ta),
                probs.slice_mut(d.probs_len()),
                qm.rb(),
                km.rb(),
                vm.rb(),
                &Mask::None,
                d,
            );
        } else {
            *dims = None;
            let g = gather
                .as_mut()
                .filter(|g| g.batch == batch)
                .expect("joint block: acts built for this batch (acts_batch)");
            // set-major copies: set b's queries [mob; man] and keys/values [prefix; mob; man]
            let one = ExpertSplit {
                len: split.len.map(|l| l / batch),
            };
            let (ta1, tk1) = (one.total(), tp + one.total());
            let mut qd = g.q.mat_mut(c, batch * ta1);
            let mut kd = g.k.mat_mut(c, batch * tk1);
            let mut vd = g.v.mat_mut(c, batch * tk1);
            for b in 0..batch {
                copy(kd.rb_mut().subcols_mut(b * tk1, tp), kp);
                copy(vd.rb_mut().subcols_mut(b * tk1, tp), vp);
                for e in 0..N_EXPERTS {
                    let (te, src) = (one.len[e], split.off(e) + b * one.len[e]);
                    let dst = one.off(e);
                    copy(
                        qd.rb_mut().subcols_mut(b * ta1 + dst, te),
                        qm.rb().subcols(src, te),
                    );
                    copy(
                        kd.rb_mut().subcols_mut(b * tk1 + tp + dst, te),
                        km.rb().subcols(tp + src, te),
                    );
                    copy(
                        vd.rb_mut().subcols_mut(b * tk1 + tp + dst, te),
                        vm.rb().subcols(tp + src, te),
                    );
                }
            }
            let d = AttnDims {
                n_heads: self.n_heads,
                n_seq: batch,
                tq: ta1,
                tk: tk1,
            };
            attention_forward(
                g.att.mat_mut(c, batch * ta1),
                probs.slice_mut(d.probs_len()),
                qd.rb(),
                kd.rb(),
                vd.rb(),
                &Mask::None,
                d,
            );
            let ad = g.att.mat(c, batch * ta1);
            let mut am = att.mat_mut(c, ta);
            for b in 0..batch {
                for e in 0..N_EXPERTS {
                    let te = one.len[e];
                    copy(
                        am.rb_mut().subcols_mut(split.off(e) + b * te, te),
                        ad.subcols(b * ta1 + one.off(e), te),
                    );
                }
            }
        }
        let attm = att.mat(c, ta);
        for e in 0..N_EXPERTS {
            let (off, te) = (split.off(e), split.len[e]);
            let (w, sa) = (&self.sides[e], &mut sides[e]);
            let xe = x.subcols(off, te);
            w.wo.forward(p, sa.a.mat_mut(c, te), attm.subcols(off, te));
            gated_residual(
                sa.h.mat_mut(c, te),
                xe,
                sa.a.mat(c, te),
                w.norm1.gate(&sa.ada1, 1),
            );
            w.norm2
                .apply(&mut sa.ada2, sa.n2.mat_mut(c, te), sa.h.mat(c, te), 1);
            w.fc1.forward(p, sa.f1.mat_mut(f, te), sa.n2.mat(c, te));
            gelu_forward(sa.f1g.mat_mut(f, te), sa.f1.mat(f, te));
            w.fc2.forward(p, sa.f2.mat_mut(c, te), sa.f1g.mat(f, te));
            gated_residual(
                out.rb_mut().subcols_mut(off, te),
                sa.h.mat(c, te),
                sa.f2.mat(c, te),
                w.norm2.gate(&sa.ada2, 1),
            );
        }
    }

    /// Accumulates parameter gradients and `dx` (C, Ta), `dcond` (C, 2), `dkp`, `dvp` (C, Tp).
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub fn backward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: &mut Grads<'_, T>,
        acts: &mut JointActs<T>,
        mut dx: MatMut<'_, T>,
        mut dcond: MatMut<'_, T>,
        mut dkp: MatMut<'_, T>,
        mut dvp: MatMut<'_, T>,
        dout: MatRef<'_, T>,
        x: MatRef<'_, T>,
        cond: MatRef<'_, T>,
        split: ExpertSplit,
    ) {
        let (c, f) = (self.d_model, self.d_ff);
        let ta = split.total();
        let (d, tp) = acts.dims.expect("joint block backward before forward");
        let tk = tp + ta;
        let JointActs {
            sides,
            q,
            k,
            v,
            att,
            probs,
            dq,
            dk,
            dv,
            datt,
            dprob,
            ..
        } = acts;
        let mut dattm = datt.mat_mut(c, ta);
        fill_zero(dattm.rb_mut());
        for e in 0..N_EXPERTS {
            let (off, te) = (split.off(e), split.len[e]);
            let (w, sa) = (&self.sides[e], &mut sides[e]);
            let ce = cond.subcols(e, 1);
            let doute = dout.subcols(off, te);
            // out = h + g₂ ⊙ f2
            copy(sa.dh.mat_mut(c, te), doute);
            gated_branch_backward(
                sa.df2.mat_mut(c, te),
                sa.dgate2.mat_mut(c, 1),
                doute,
                sa.f2.mat(c, te),
                w.norm2.gate(&sa.ada2, 1),
            );
            fill_zero(sa.df1g.mat_mut(f, te));
            w.fc2.backward(
                p,
                g,
                Some(sa.df1g.mat_mut(f, te)),
                sa.df2.mat(c, te),
                sa.f1g.mat(f, te),
            );
            fill_zero(sa.df1.mat_mut(f, te));
            gelu_backward(sa.df1.mat_mut(f, te), sa.df1g.mat(f, te), sa.f1.mat(f, te));
            fill_zero(sa.dn2.mat_mut(c, te));
            w.fc1.backward(
                p,
                g,
                Some(sa.dn2.mat_mut(c, te)),
                sa.df1.mat(f, te),
                sa.n2.mat(c, te),
            );
            w.norm2.backward(
                p,
                g,
                &mut sa.ada2,
                sa.dh.mat_mut(c, te),
                Some(dcond.rb_mut().subcols_mut(e, 1)),
                sa.dn2.mat(c, te),
                Some(sa.dgate2.mat(c, 1)),
                sa.h.mat(c, te),
                ce,
            );
            // h = x + g₁ ⊙ a
            add_assign(dx.rb_mut().subcols_mut(off, te), sa.dh.mat(c, te));
            gated_branch_backward(
                sa.da.mat_mut(c, te),
                sa.dgate1.mat_mut(c, 1),
                sa.dh.mat(c, te),
                sa.a.mat(c, te),
                w.norm1.gate(&sa.ada1, 1),
            );
            w.wo.backward(
                p,
                g,
                Some(dattm.rb_mut().subcols_mut(off, te)),
                sa.da.mat(c, te),
                att.mat(c, ta).subcols(off, te),
            );
        }
        let mut dqm = dq.mat_mut(c, ta);
        let mut dkm = dk.mat_mut(c, tk);
        let mut dvm = dv.mat_mut(c, tk);
        fill_zero(dqm.rb_mut());
        fill_zero(dkm.rb_mut());
        fill_zero(dvm.rb_mut());
        attention_backward(
            dqm.rb_mut(),
            dkm.rb_mut(),
            dvm.rb_mut(),
            dprob.slice_mut(tk * ta),
            datt.mat(c, ta),
            probs.slice(d.probs_len()),
            q.mat(c, ta),
            k.mat(c, tk),
            v.mat(c, tk),
            d,
        );
        add_assign(dkp.rb_mut(), dkm.rb().subcols(0, tp));
        add_assign(dvp.rb_mut(), dvm.rb().subcols(0, tp));
        for e in 0..N_EXPERTS {
            let (off, te) = (split.off(e), split.len[e]);
            let (w, sa) = (&self.sides[e], &mut sides[e]);
            let xe = x.subcols(off, te);
            let ce = cond.subcols(e, 1);
            let mut dn1 = sa.dn1.mat_mut(c, te);
            fill_zero(dn1.rb_mut());
            let n1 = sa.n1.mat(c, te);
            w.wq.backward(p, g, Some(dn1.rb_mut()), dqm.rb().subcols(off, te), n1);
            w.wk.backward(p, g, Some(dn1.rb_mut()), dkm.rb().subcols(tp + off, te), n1);
            w.wv.backward(p, g, Some(dn1.rb_mut()), dvm.rb().subcols(tp + off, te), n1);
            w.norm1.backward(
                p,
                g,
                &mut sa.ada1,
                dx.rb_mut().subcols_mut(off, te),
                Some(dcond.rb_mut().subcols_mut(e, 1)),
                sa.dn1.mat(c, te),
                Some(sa.dgate1.mat(c, 1)),
                xe,
                ce,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_nn::gradcheck::{check_gradient, Tolerance};
    use faer::Mat;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    struct State {
        store: ParamStore<f64>,
        x: Vec<f64>,    // (C, Ta)
        cond: Vec<f64>, // (C, 2)
        kp: Vec<f64>,   // (C, Tp)
        vp: Vec<f64>,   // (C, Tp)
    }

    #[test]
    fn joint_policy_block_backward_matches_finite_differences() {
        let (c, heads, ff, tp) = (8, 2, 12, 3);
        let split = ExpertSplit { len: [3, 2] };
        let ta = split.total();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut store = ParamStore::<f64>::new();
        let block = JointBlock::new(&mut store, "b", c, heads, ff);
        store.init(&mut rng);
        // open the adaLN-Zero gates so every path carries gradient
        for v in store.values_mut() {
            *v += rng.gen_range(-0.3..0.3);
        }
        let mut r = |n: usize| -> Vec<f64> { (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect() };
        let w = r(c * ta); // loss weights
        let mut st = State {
            store,
            x: r(c * ta),
            cond: r(c * 2),
            kp: r(c * tp),
            vp: r(c * tp),
        };
        let mut acts = block.acts::<f64>(split, tp);
        let loss = |st: &mut State, acts: &mut JointActs<f64>| -> f64 {
            let mut out = Mat::<f64>::zeros(c, ta);
            block.forward(
                &st.store.params(),
                acts,
                out.as_mut(),
                MatRef::from_column_major_slice(&st.x, c, ta),
                MatRef::from_column_major_slice(&st.cond, c, 2),
                MatRef::from_column_major_slice(&st.kp, c, tp),
                MatRef::from_column_major_slice(&st.vp, c, tp),
                split,
            );
            (0..ta)
                .flat_map(|j| (0..c).map(move |i| (i, j)))
                .map(|(i, j)| out[(i, j)] * w[j * c + i])
                .sum()
        };
        loss(&mut st, &mut acts);
        let dout = MatRef::from_column_major_slice(&w, c, ta);
        let (mut dx, mut dcond) = (Mat::<f64>::zeros(c, ta), Mat::<f64>::zeros(c, 2));
        let (mut dkp, mut dvp) = (Mat::<f64>::zeros(c, tp), Mat::<f64>::zeros(c, tp));
        st.store.zero_grad();
        {
            let xs = st.x.clone();
            let cs = st.cond.clone();
            let (p, mut g) = st.store.split();
            block.backward(
                &p,
                &mut g,
                &mut acts,
                dx.as_mut(),
                dcond.as_mut(),
                dkp.as_mut(),
                dvp.as_mut(),
                dout,
                MatRef::from_column_major_slice(&xs, c, ta),
                MatRef::from_column_major_slice(&cs, c, 2),
                split,
            );
        }
        let flat = |m: &Mat<f64>| -> Vec<f64> {
            (0..m.ncols())
                .flat_map(|j| (0..m.nrows()).map(move |i| (i, j)))
                .map(|(i, j)| m[(i, j)])
                .collect()
        };
        let tol = Tolerance::default();
        let analytic = st.store.grads().to_vec();
        let mut a2 = acts.clone();
        check_gradient(
            "params",
            &mut st,
            |s| s.store.values_mut(),
            &analytic,
            |s| loss(s, &mut a2),
            tol,
        )
        .unwrap();
        let mut a2 = acts.clone();
        check_gradient(
            "x",
            &mut st,
            |s| &mut s.x,
            &flat(&dx),
            |s| loss(s, &mut a2),
            tol,
        )
        .unwrap();
        let mut a2 = acts.clone();
        check_gradient(
            "cond",
            &mut st,
            |s| &mut s.cond,
            &flat(&dcond),
            |s| loss(s, &mut a2),
            tol,
        )
        .unwrap();
        let mut a2 = acts.clone();
        check_gradient(
            "kp",
            &mut st,
            |s| &mut s.kp,
            &flat(&dkp),
            |s| loss(s, &mut a2),
            tol,
        )
        .unwrap();
        let mut a2 = acts.clone();
        check_gradient(
            "vp",
            &mut st,
            |s| &mut s.vp,
            &flat(&dvp),
            |s| loss(s, &mut a2),
            tol,
        )
        .unwrap();
    }

    #[test]
    fn experts_interact_only_through_the_joint_attention() {
        // Zeroing the other expert's tokens changes this expert's output only via attention:
        // with the attention branch gated shut (gate = 0 at init), experts are independent.
        let (c, tp) = (8, 2);
        let split = ExpertSplit { len: [2, 2] };
        let mut store = ParamStore::<f64>::new();
        let block = JointBlock::new(&mut store, "b", c, 2, 8);
        store.init(&mut ChaCha8Rng::seed_from_u64(1));
        // give MLP gates a value but keep attention gates closed: norm1 gate rows stay zero
        for e in 0..2 {
            let id = block.sides[e].norm2.modulation.bias.unwrap();
            store.value_mut(id).iter_mut().for_each(|v| *v = 0.5);
        }
        let mut acts = block.acts::<f64>(split, tp);
        let run = |x: &[f64], acts: &mut JointActs<f64>| {
            let mut out = Mat::<f64>::zeros(c, 4);
            let cond = vec![0.1; c * 2];
            let kv = vec![0.3; c * tp];
            block.forward(
                &store.params(),
                acts,
                out.as_mut(),
                MatRef::from_column_major_slice(x, c, 4),
                MatRef::from_column_major_slice(&cond, c, 2),
                MatRef::from_column_major_slice(&kv, c, tp),
                MatRef::from_column_major_slice(&kv, c, tp),
                split,
            );
            out
        };
        let x: Vec<f64> = (0..c * 4).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut x2 = x.clone();
        x2[2 * c..].iter_mut().for_each(|v| *v = -*v);
        let (a, b) = (run(&x, &mut acts), run(&x2, &mut acts));
        for j in 0..2 {
            for i in 0..c {
                assert_eq!(
                    a[(i, j)],
                    b[(i, j)],
                    "mobility tokens must not see manipulation"
                );
            }
        }
    }
}
