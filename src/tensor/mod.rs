//! The [`Tensor`] type: an immutable n-dimensional array that remembers how it was made.

pub mod shape;
pub mod storage;

use crate::autograd::{self, BackwardFn, Keep, Node, NodeBody};
use crate::error::{Error, Result};
pub use furrow_kernels::Aligned;
use furrow_kernels::Float;
use rand::{Rng, SeedableRng};
use std::fmt;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
pub use storage::{live_buffers, peak_live_bytes, reset_peak_live_bytes, Storage};

static NEXT_ID: AtomicUsize = AtomicUsize::new(1);

/// An n-dimensional array of `T` (f32 or f64), contiguous and row-major.
///
/// Cloning is cheap (an `Arc`); tensors are immutable, so ops always return new tensors,
/// and tensors made by [`reshape`](Tensor::reshape) or [`detach`](Tensor::detach) share storage.
/// A tensor made by an op on tensors that require gradients records that op (its node), so
/// [`crate::grad`] can differentiate through it.
pub struct Tensor<T: Float = f32>(pub(crate) Arc<Inner<T>>);

pub(crate) struct Inner<T: Float> {
    pub(crate) id: usize,
    /// `None` in a graph handle: a parent whose data its child's backward does not read (see
    /// [`Keep`]), so the graph does not keep the buffer alive.
    pub(crate) storage: Option<Arc<Storage<T>>>,
    pub(crate) shape: Vec<usize>,
    pub(crate) requires_grad: bool,
    pub(crate) node: Option<Arc<Node<T>>>,
}

impl<T: Float> Clone for Tensor<T> {
    fn clone(&self) -> Self {
        Tensor(self.0.clone())
    }
}

impl<T: Float> Drop for Inner<T> {
    // Long chains of ops would drop recursively and overflow the stack; unlink them iteratively.
    fn drop(&mut self) {
        let Some(node) = self.node.take() else { return };
        let mut stack = Vec::new();
        unlink(node, &mut stack);
        while let Some(t) = stack.pop() {
            if let Ok(mut inner) = Arc::try_unwrap(t.0) {
                if let Some(n) = inner.node.take() {
                    unlink(n, &mut stack);
                }
            }
        }
    }
}

/// Moves the parents of a node that nothing else refers to onto `stack`.
fn unlink<T: Float>(node: Arc<Node<T>>, stack: &mut Vec<Tensor<T>>) {
    if let Ok(n) = Arc::try_unwrap(node) {
        let body = n.body.into_inner().unwrap_or_else(|e| e.into_inner());
        if let Some(b) = body {
            stack.extend(b.parents);
        }
    }
}

impl<T: Float> Tensor<T> {
    fn build(
        storage: Arc<Storage<T>>,
        shape: Vec<usize>,
        requires_grad: bool,
        node: Option<Arc<Node<T>>>,
    ) -> Self {
        debug_assert_eq!(storage.as_slice().len(), shape::numel(&shape));
        Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            storage: Some(storage),
            shape,
            requires_grad,
            node,
        }))
    }

    /// A constant tensor from a vector and a shape; errors if the sizes disagree.
    pub fn from_vec(data: Vec<T>, shape: &[usize]) -> Result<Self> {
        if data.len() != shape::numel(shape) {
            return Err(Error::shape(
                "from_vec",
                format!("{} elements cannot have shape {shape:?}", data.len()),
            ));
        }
        Ok(Self::build(
            Arc::new(Storage::new(data)),
            shape.to_vec(),
            false,
            None,
        ))
    }

    /// A constant made by an op's forward, with no graph (crate use: sizes already known).
    pub(crate) fn raw(data: Vec<T>, shape: Vec<usize>) -> Self {
        Self::build(Arc::new(Storage::new(data)), shape, false, None)
    }

    /// The result of an op: records the node when grad mode is on and a parent requires grad.
    pub(crate) fn from_op(
        data: Vec<T>,
        shape: Vec<usize>,
        op: &'static str,
        parents: &[&Tensor<T>],
        backward: impl BackwardFn<T> + 'static,
    ) -> Self {
        Self::from_op_keep(data, shape, op, parents, Keep::ALL, backward)
    }

    /// [`from_op`](Self::from_op) for a backward that reads only the data `keep` names: the
    /// graph holds the other parents (and the output) as handles without data.
    pub(crate) fn from_op_keep(
        data: Vec<T>,
        shape: Vec<usize>,
        op: &'static str,
        parents: &[&Tensor<T>],
        keep: Keep,
        backward: impl BackwardFn<T> + 'static,
    ) -> Self {
        let storage = Arc::new(Storage::new(data));
        Self::from_op_keeping(storage, shape, op, parents, keep, backward)
    }

    /// [`from_op_keep`](Self::from_op_keep) over an existing storage (views, in-place results).
    pub(crate) fn from_op_keeping(
        storage: Arc<Storage<T>>,
        shape: Vec<usize>,
        op: &'static str,
        parents: &[&Tensor<T>],
        keep: Keep,
        backward: impl BackwardFn<T> + 'static,
    ) -> Self {
        Self::record(storage, shape, op, parents, keep, keep, backward, None)
    }

    /// The result of an op whose output the graph does not keep ([`autograd::Remat`]): a
    /// consumer's backward that reads it gets it from the caller while the caller still holds
    /// it, else from `forward` run again on the parents, which the graph therefore keeps (as
    /// data, or as handles recomputed in turn). `reads`: what the backward reads (the output
    /// too, recomputed in the same way).
    pub(crate) fn from_op_remat(
        data: Vec<T>,
        shape: Vec<usize>,
        op: &'static str,
        parents: &[&Tensor<T>],
        reads: Keep,
        backward: impl BackwardFn<T> + 'static,
        forward: autograd::RematFn<T>,
    ) -> Self {
        let storage = Arc::new(Storage::new(data));
        let keep = if reads.out {
            Keep::ALL_PARENTS.and_out()
        } else {
            Keep::ALL_PARENTS
        };
        Self::record(
            storage,
            shape,
            op,
            parents,
            keep,
            reads,
            backward,
            Some(forward),
        )
    }

    /// Builds the tensor and, when grad mode is on and a parent requires grad, its node: the
    /// parents `keep` names whole (or as handles to recompute, where they are
    /// [`Tensor::is_rematerialized`]), the others as handles.
    #[allow(clippy::too_many_arguments)]
    fn record(
        storage: Arc<Storage<T>>,
        shape: Vec<usize>,
        op: &'static str,
        parents: &[&Tensor<T>],
        keep: Keep,
        reads: Keep,
        backward: impl BackwardFn<T> + 'static,
        remat: Option<autograd::RematFn<T>>,
    ) -> Self {
        crate::profile::lap(op);
        let track = autograd::is_grad_enabled() && parents.iter().any(|p| p.requires_grad());
        let node = track.then(|| {
            let mut remat_parents = 0u32;
            let saved = parents
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    if !keep.parent(i) {
                        p.handle()
                    } else if p.is_rematerialized() {
                        if reads.parent(i) {
                            remat_parents |= 1 << i;
                        }
                        p.handle()
                    } else {
                        (*p).clone()
                    }
                })
                .collect();
            Arc::new(Node {
                op,
                body: std::sync::Mutex::new(Some(NodeBody {
                    parents: saved,
                    backward: Box::new(backward),
                    out: (keep.out && remat.is_none()).then(|| storage.clone()),
                    remat_parents,
                    remat_out: keep.out && remat.is_some(),
                })),
                remat: remat.map(|forward| autograd::Remat {
                    out: Arc::downgrade(&storage),
                    forward,
                }),
            })
        });
        Self::build(storage, shape, track, node)
    }

    /// True if the graph recomputes this tensor rather than keeping its data (see
    /// [`autograd::Remat`]).
    pub(crate) fn is_rematerialized(&self) -> bool {
        self.0.node.as_ref().is_some_and(|n| n.remat.is_some())
    }

    /// The graph's view of this tensor without its data: same id, shape and history.
    pub(crate) fn handle(&self) -> Self {
        if self.0.storage.is_none() {
            return self.clone();
        }
        Tensor(Arc::new(Inner {
            id: self.0.id,
            storage: None,
            shape: self.0.shape.clone(),
            requires_grad: self.0.requires_grad,
            node: self.0.node.clone(),
        }))
    }

    /// This tensor with `storage` as its data (a handle made whole again).
    pub(crate) fn with_storage(&self, storage: Arc<Storage<T>>) -> Self {
        Tensor(Arc::new(Inner {
            id: self.0.id,
            storage: Some(storage),
            shape: self.0.shape.clone(),
            requires_grad: self.0.requires_grad,
            node: self.0.node.clone(),
        }))
    }

    /// True if this is a graph handle without data.
    pub(crate) fn is_handle(&self) -> bool {
        self.0.storage.is_none()
    }

    /// A scalar (rank-0) constant.
    pub fn scalar(v: T) -> Self {
        Self::raw(vec![v], vec![])
    }

    /// All zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, T::ZERO)
    }

    /// All ones.
    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, T::ONE)
    }

    /// Every element `v`.
    pub fn full(shape: &[usize], v: T) -> Self {
        Self::raw(vec![v; shape::numel(shape)], shape.to_vec())
    }

    /// Zeros of the same shape as `self`.
    pub fn zeros_like(&self) -> Self {
        Self::zeros(self.shape())
    }

    /// Ones of the same shape as `self`.
    pub fn ones_like(&self) -> Self {
        Self::ones(self.shape())
    }

    /// Uniform samples in `[lo, hi)` from a seeded generator.
    pub fn rand_uniform(shape: &[usize], lo: f64, hi: f64, seed: u64) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        Self::rand_uniform_with(shape, lo, hi, &mut rng)
    }

    /// Uniform samples in `[lo, hi)` from the caller's generator.
    pub fn rand_uniform_with(shape: &[usize], lo: f64, hi: f64, rng: &mut impl Rng) -> Self {
        let n = shape::numel(shape);
        let data = (0..n)
            .map(|_| T::from_f64(rng.random_range(lo..hi)))
            .collect();
        Self::raw(data, shape.to_vec())
    }

    /// Normal samples with the given mean and standard deviation from a seeded generator.
    pub fn randn(shape: &[usize], mean: f64, std: f64, seed: u64) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        Self::randn_with(shape, mean, std, &mut rng)
    }

    /// Normal samples (Box-Muller) from the caller's generator.
    pub fn randn_with(shape: &[usize], mean: f64, std: f64, rng: &mut impl Rng) -> Self {
        let n = shape::numel(shape);
        let mut data = Vec::with_capacity(n);
        while data.len() < n {
            let u1: f64 = 1.0 - rng.random::<f64>();
            let u2: f64 = rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            let th = 2.0 * std::f64::consts::PI * u2;
            data.push(T::from_f64(mean + std * r * th.cos()));
            if data.len() < n {
                data.push(T::from_f64(mean + std * r * th.sin()));
            }
        }
        Self::raw(data, shape.to_vec())
    }

    /// A leaf that requires gradients, sharing this tensor's storage (like `requires_grad_(True)`).
    pub fn requires_grad_(&self) -> Self {
        Self::build(self.storage().clone(), self.0.shape.clone(), true, None)
    }

    /// The same values with no history: gradients do not flow through the result.
    pub fn detach(&self) -> Self {
        Self::build(self.storage().clone(), self.0.shape.clone(), false, None)
    }

    /// True for a leaf marked with `requires_grad_` or a tensor computed from one.
    pub fn requires_grad(&self) -> bool {
        self.0.requires_grad
    }

    /// True if the tensor was made by a recorded op (it has a backward node).
    pub fn has_grad_fn(&self) -> bool {
        self.0.node.is_some()
    }

    /// Name of the op that made this tensor, if recorded.
    pub fn op_name(&self) -> Option<&'static str> {
        self.0.node.as_ref().map(|n| n.op)
    }

    /// A process-unique id (distinct for each tensor, even when storage is shared).
    pub fn id(&self) -> usize {
        self.0.id
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.0.shape
    }

    /// Number of axes.
    pub fn rank(&self) -> usize {
        self.0.shape.len()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        shape::numel(&self.0.shape)
    }

    /// The elements in row-major order.
    pub fn data(&self) -> &[T] {
        self.storage().as_slice()
    }

    /// The data, writable, where nothing else can see it change: no graph, and neither this
    /// tensor nor its buffer shared (crate use: gradients accumulated in place).
    pub(crate) fn unshared_data_mut(&mut self) -> Option<&mut [T]> {
        let inner = Arc::get_mut(&mut self.0)?;
        if inner.node.is_some() || inner.requires_grad {
            return None;
        }
        Some(Arc::get_mut(inner.storage.as_mut()?)?.as_mut_slice())
    }

    /// The shared storage (crate use: ops that reuse a buffer).
    pub(crate) fn storage(&self) -> &Arc<Storage<T>> {
        match &self.0.storage {
            Some(s) => s,
            // A backward rule read a parent its op declared it would not (a bug in that op's Keep).
            None => panic!(
                "internal error: the data of a graph handle (tensor {} of shape {:?}, made by {}) \
                 was read; its consumer's backward must keep it",
                self.0.id,
                self.0.shape,
                self.op_name().unwrap_or("a leaf")
            ),
        }
    }

    /// A copy of the elements.
    pub fn to_vec(&self) -> Vec<T> {
        self.data().to_vec()
    }

    /// The element at a multi-index; errors if it is out of range.
    pub fn get(&self, index: &[usize]) -> Result<T> {
        let shp = self.shape();
        if index.len() != shp.len() || index.iter().zip(shp).any(|(i, s)| i >= s) {
            return Err(Error::shape(
                "get",
                format!("index {index:?} is out of range for shape {shp:?}"),
            ));
        }
        let st = shape::strides(shp);
        Ok(self.data()[index.iter().zip(&st).map(|(i, s)| i * s).sum::<usize>()])
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<T> {
        if self.numel() != 1 {
            return Err(Error::shape(
                "item",
                format!(
                    "item() needs one element, the tensor has shape {:?}",
                    self.shape()
                ),
            ));
        }
        Ok(self.data()[0])
    }

    /// An ndarray copy of the values.
    pub fn to_ndarray(&self) -> ndarray::ArrayD<T> {
        ndarray::ArrayD::from_shape_vec(ndarray::IxDyn(self.shape()), self.to_vec())
            .expect("tensor data matches its shape")
    }

    /// A constant tensor from any ndarray array (copied into row-major order).
    pub fn from_ndarray<S, D>(a: &ndarray::ArrayBase<S, D>) -> Self
    where
        S: ndarray::Data<Elem = T>,
        D: ndarray::Dimension,
    {
        let shape = a.shape().to_vec();
        let data: Vec<T> = a.iter().copied().collect();
        Self::raw(data, shape)
    }

    /// The same values converted to another element type (no gradient flows across).
    pub fn cast<U: Float>(&self) -> Tensor<U> {
        Tensor::raw(
            self.data()
                .iter()
                .map(|v| U::from_f64(v.to_f64()))
                .collect(),
            self.shape().to_vec(),
        )
    }

    /// True if every element is finite.
    pub fn all_finite(&self) -> bool {
        use rayon::prelude::*;
        let d = self.data();
        if d.len() >= 1 << 16 {
            d.par_chunks(1 << 14)
                .all(|c| c.iter().all(|v| v.is_finite()))
        } else {
            d.iter().all(|v| v.is_finite())
        }
    }
}

impl<T: Float> fmt::Debug for Tensor<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.data();
        let shown: Vec<String> = d.iter().take(8).map(|v| format!("{v:.6}")).collect();
        write!(
            f,
            "Tensor<{}>{:?}[{}{}]{}",
            T::DTYPE,
            self.shape(),
            shown.join(", "),
            if d.len() > 8 { ", ..." } else { "" },
            match self.op_name() {
                Some(op) => format!(" grad_fn={op}"),
                None if self.requires_grad() => " requires_grad".to_string(),
                None => String::new(),
            }
        )
    }
}
