//! The parameter store: one slab of values and one slab of gradients, with
//! named tensors (name, shape, offset) that layers refer to by [`ParamId`].
//! It is not an optimiser (see `adamw`) and does no IO (see `checkpoint`).

use crate::Scalar;
use faer::{MatMut, MatRef};
use rand::Rng;
use rand_distr::{Distribution, Normal, Uniform};
use std::collections::HashMap;

/// Index of a tensor in a [`ParamStore`]; layers hold these, never the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// Position of the tensor in registration order.
    pub fn index(self) -> usize {
        self.0
    }
}

/// How a tensor is initialised by [`ParamStore::init`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    Zeros,
    Ones,
    Const(f64),
    /// Uniform(-a, a) with a = gain * sqrt(6 / (fan_in + fan_out)) (Glorot/Xavier).
    XavierUniform {
        fan_in: usize,
        fan_out: usize,
        gain: f64,
    },
    /// Uniform(-a, a) with a = sqrt(3) * gain / sqrt(fan_in) (Kaiming/He, "fan_in" mode).
    KaimingUniform {
        fan_in: usize,
        gain: f64,
    },
    /// Normal(0, std).
    Normal {
        std: f64,
    },
}

/// Metadata of one named tensor.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    /// Dotted name, e.g. `policy.block0.attn.wq.weight`.
    pub name: String,
    /// `[rows]` or `[rows, cols]`; a 2-D tensor is stored column-major in the
    /// slab (so it views as a faer matrix) and row-major on disk.
    pub shape: Vec<usize>,
    /// Start in the slab.
    pub offset: usize,
    /// Number of elements.
    pub len: usize,
    /// Whether AdamW applies weight decay (false for biases, norms, embeddings' gains...).
    pub decay: bool,
    pub init: Init,
}

impl TensorInfo {
    /// Rows and columns of the matrix view (`[n]` views as `(n, 1)`).
    pub fn rows_cols(&self) -> (usize, usize) {
        match self.shape.as_slice() {
            [r] => (*r, 1),
            [r, c] => (*r, *c),
            _ => unreachable!("only 1-D and 2-D tensors are registered"),
        }
    }
}

/// One slab of parameters and one of gradients, with named views.
///
/// Allocation happens in [`ParamStore::add`] (the slabs grow) and nowhere else.
#[derive(Clone, Debug)]
pub struct ParamStore<T> {
    infos: Vec<TensorInfo>,
    by_name: HashMap<String, usize>,
    value: Vec<T>, // (n_params)
    grad: Vec<T>,  // (n_params)
}

impl<T: Scalar> Default for ParamStore<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Scalar> ParamStore<T> {
    pub fn new() -> Self {
        Self {
            infos: Vec::new(),
            by_name: HashMap::new(),
            value: Vec::new(),
            grad: Vec::new(),
        }
    }

    /// Registers a tensor of shape `[rows]` or `[rows, cols]`, zero-valued
    /// until [`ParamStore::init`]. Panics on a duplicate name or another rank.
    #[track_caller]
    pub fn add(&mut self, name: &str, shape: &[usize], init: Init, decay: bool) -> ParamId {
        assert!(
            shape.len() == 1 || shape.len() == 2,
            "tensor `{name}`: only 1-D and 2-D tensors are supported, got {shape:?}"
        );
        assert!(
            !self.by_name.contains_key(name),
            "tensor `{name}` is registered twice"
        );
        let len: usize = shape.iter().product();
        let offset = self.value.len();
        self.value.resize(offset + len, T::ZERO);
        self.grad.resize(offset + len, T::ZERO);
        let id = self.infos.len();
        self.infos.push(TensorInfo {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset,
            len,
            decay,
            init,
        });
        self.by_name.insert(name.to_string(), id);
        ParamId(id)
    }

    /// Fills every tensor from its [`Init`], in registration order, from `rng`.
    /// The same seed and the same model give the same values.
    pub fn init(&mut self, rng: &mut impl Rng) {
        for info in &self.infos {
            let dst = &mut self.value[info.offset..info.offset + info.len];
            fill_init(dst, info.init, rng);
        }
    }

    /// Re-initialises one tensor from `rng`.
    pub fn init_tensor(&mut self, id: ParamId, rng: &mut impl Rng) {
        let info = &self.infos[id.0];
        let dst = &mut self.value[info.offset..info.offset + info.len];
        fill_init(dst, info.init, rng);
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.infos.len()
    }
    pub fn is_empty(&self) -> bool {
        self.infos.is_empty()
    }
    /// Number of scalar parameters.
    pub fn n_params(&self) -> usize {
        self.value.len()
    }
    /// Tensor metadata in registration order.
    pub fn infos(&self) -> &[TensorInfo] {
        &self.infos
    }
    pub fn info(&self, id: ParamId) -> &TensorInfo {
        &self.infos[id.0]
    }
    /// Looks a tensor up by name.
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.by_name.get(name).map(|&i| ParamId(i))
    }
    /// Sets the weight-decay flag of every tensor whose name satisfies `pred`.
    pub fn set_decay(&mut self, pred: impl Fn(&str) -> bool, decay: bool) {
        for info in &mut self.infos {
            if pred(&info.name) {
                info.decay = decay;
            }
        }
    }

    /// The whole value slab.
    pub fn values(&self) -> &[T] {
        &self.value
    }
    pub fn values_mut(&mut self) -> &mut [T] {
        &mut self.value
    }
    /// The whole gradient slab.
    pub fn grads(&self) -> &[T] {
        &self.grad
    }
    pub fn grads_mut(&mut self) -> &mut [T] {
        &mut self.grad
    }
    /// Values and gradients at once (for optimisers).
    pub fn values_and_grads_mut(&mut self) -> (&mut [T], &mut [T]) {
        (&mut self.value, &mut self.grad)
    }

    /// Metadata, values and gradients at once (for optimisers).
    pub fn parts_mut(&mut self) -> (&[TensorInfo], &mut [T], &mut [T]) {
        (&self.infos, &mut self.value, &mut self.grad)
    }

    /// One tensor's values.
    pub fn value(&self, id: ParamId) -> &[T] {
        let i = &self.infos[id.0];
        &self.value[i.offset..i.offset + i.len]
    }
    pub fn value_mut(&mut self, id: ParamId) -> &mut [T] {
        let i = &self.infos[id.0];
        &mut self.value[i.offset..i.offset + i.len]
    }
    /// One tensor's gradient.
    pub fn grad(&self, id: ParamId) -> &[T] {
        let i = &self.infos[id.0];
        &self.grad[i.offset..i.offset + i.len]
    }
    pub fn grad_mut(&mut self, id: ParamId) -> &mut [T] {
        let i = &self.infos[id.0];
        &mut self.grad[i.offset..i.offset + i.len]
    }

    /// Read-only view for forward passes.
    pub fn params(&self) -> Params<'_, T> {
        Params {
            infos: &self.infos,
            data: &self.value,
        }
    }
    /// Values to read and the store's own gradients to accumulate into (for backward passes).
    pub fn split(&mut self) -> (Params<'_, T>, Grads<'_, T>) {
        (
            Params {
                infos: &self.infos,
                data: &self.value,
            },
            Grads {
                infos: &self.infos,
                data: &mut self.grad,
            },
        )
    }
    /// Values to read and an external gradient slab of the same layout
    /// (e.g. one per rayon worker, summed later with [`ParamStore::add_grads`]).
    #[track_caller]
    pub fn split_with<'a>(&'a self, grad: &'a mut [T]) -> (Params<'a, T>, Grads<'a, T>) {
        assert_eq!(
            grad.len(),
            self.value.len(),
            "gradient slab has the wrong length"
        );
        (
            Params {
                infos: &self.infos,
                data: &self.value,
            },
            Grads {
                infos: &self.infos,
                data: grad,
            },
        )
    }
    /// A zeroed gradient slab of this store's layout.
    pub fn new_grad_slab(&self) -> Vec<T> {
        vec![T::ZERO; self.value.len()]
    }
    /// `grad += other` over the whole slab.
    #[track_caller]
    pub fn add_grads(&mut self, other: &[T]) {
        assert_eq!(other.len(), self.grad.len());
        for (g, o) in self.grad.iter_mut().zip(other) {
            *g += *o;
        }
    }

    /// Sets every gradient to zero.
    pub fn zero_grad(&mut self) {
        self.grad.fill(T::ZERO);
    }

    /// Euclidean norm of all gradients together (accumulated in f64).
    pub fn grad_norm(&self) -> f64 {
        self.grad
            .iter()
            .map(|g| {
                let g = g.to_f64();
                g * g
            })
            .sum::<f64>()
            .sqrt()
    }

    /// Scales all gradients so that their global norm is at most `max_norm`;
    /// returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        let norm = self.grad_norm();
        if norm > max_norm && norm > 0.0 {
            let s = T::from_f64(max_norm / (norm + 1e-12));
            for g in &mut self.grad {
                *g *= s;
            }
        }
        norm
    }

    /// The same tensors converted to another scalar type (gradients zeroed).
    pub fn cast<U: Scalar>(&self) -> ParamStore<U> {
        ParamStore {
            infos: self.infos.clone(),
            by_name: self.by_name.clone(),
            value: self.value.iter().map(|v| U::from_f64(v.to_f64())).collect(),
            grad: vec![U::ZERO; self.grad.len()],
        }
    }
}

/// Read-only access to parameter values by id.
#[derive(Clone, Copy)]
pub struct Params<'a, T> {
    infos: &'a [TensorInfo],
    data: &'a [T],
}

impl<'a, T: Scalar> Params<'a, T> {
    /// The tensor as a column-major `(rows, cols)` matrix (`[n]` is `(n, 1)`).
    pub fn mat(&self, id: ParamId) -> MatRef<'a, T> {
        let i = &self.infos[id.0];
        let (r, c) = i.rows_cols();
        MatRef::from_column_major_slice(&self.data[i.offset..i.offset + i.len], r, c)
    }
    /// The tensor as a flat slice.
    pub fn slice(&self, id: ParamId) -> &'a [T] {
        let i = &self.infos[id.0];
        &self.data[i.offset..i.offset + i.len]
    }
}

/// Write access to gradients by id; backward passes add into these.
pub struct Grads<'a, T> {
    infos: &'a [TensorInfo],
    data: &'a mut [T],
}

impl<T: Scalar> Grads<'_, T> {
    /// The gradient as a column-major `(rows, cols)` matrix.
    pub fn mat_mut(&mut self, id: ParamId) -> MatMut<'_, T> {
        let i = &self.infos[id.0];
        let (r, c) = i.rows_cols();
        MatMut::from_column_major_slice_mut(&mut self.data[i.offset..i.offset + i.len], r, c)
    }
    /// The gradient as a flat slice.
    pub fn slice_mut(&mut self, id: ParamId) -> &mut [T] {
        let i = &self.infos[id.0];
        &mut self.data[i.offset..i.offset + i.len]
    }
}

fn fill_init<T: Scalar>(dst: &mut [T], init: Init, rng: &mut impl Rng) {
    match init {
        Init::Zeros => dst.fill(T::ZERO),
        Init::Ones => dst.fill(T::ONE),
        Init::Const(c) => dst.fill(T::from_f64(c)),
        Init::XavierUniform {
            fan_in,
            fan_out,
            gain,
        } => {
            let a = gain * (6.0 / (fan_in + fan_out).max(1) as f64).sqrt();
            fill_uniform(dst, a, rng);
        }
        Init::KaimingUniform { fan_in, gain } => {
            let a = 3f64.sqrt() * gain / (fan_in.max(1) as f64).sqrt();
            fill_uniform(dst, a, rng);
        }
        Init::Normal { std } => {
            let d = Normal::new(0.0, std).expect("init std must be finite and >= 0");
            for x in dst {
                *x = T::from_f64(d.sample(rng));
            }
        }
    }
}

fn fill_uniform<T: Scalar>(dst: &mut [T], a: f64, rng: &mut impl Rng) {
    if a == 0.0 {
        dst.fill(T::ZERO);
        return;
    }
    let d = Uniform::new(-a, a);
    for x in dst {
        *x = T::from_f64(d.sample(rng));
    }
}
