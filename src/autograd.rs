//! Define-by-run reverse-mode autodiff with gradients of any order.
//!
//! Every op records a node: its parents and a backward rule. A backward rule is written in
//! terms of other tensor ops, so when [`grad`] runs with `create_graph`, the gradient it
//! returns is itself recorded and can be differentiated again, to any order. Without
//! `create_graph` the rules run in no-grad mode and the results are constants.

use crate::error::{Error, Result};
use crate::tensor::{Storage, Tensor};
use furrow_kernels::Float;
use std::cell::Cell;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, Weak};

/// A backward rule: given the gradient of the output, the op's parents and its output,
/// the gradient for each parent (`None` where the parent gets none).
pub trait BackwardFn<T: Float>:
    Fn(&Tensor<T>, &[Tensor<T>], &Tensor<T>) -> Result<Vec<Option<Tensor<T>>>> + Send + Sync
{
}

impl<T: Float, F> BackwardFn<T> for F where
    F: Fn(&Tensor<T>, &[Tensor<T>], &Tensor<T>) -> Result<Vec<Option<Tensor<T>>>> + Send + Sync
{
}

/// The record of the op that made a tensor, shared by the tensor and its graph handles.
pub(crate) struct Node<T: Float> {
    pub(crate) op: &'static str,
    /// `None` once a [`grad`] with `release_graph` has run this node's backward.
    pub(crate) body: Mutex<Option<NodeBody<T>>>,
    /// Set where the graph recomputes this node's output instead of keeping it.
    pub(crate) remat: Option<Remat<T>>,
}

/// The forward of an op again, on its parents (all with data): the output's elements.
pub(crate) type RematFn<T> = Box<dyn Fn(&[Tensor<T>]) -> Result<Vec<T>> + Send + Sync>;

/// How a graph gets back the output of a node it does not keep: from the caller while the
/// caller still holds the buffer, else by running the forward again on the node's parents
/// (themselves kept, or recomputed in turn). The LSLR fast weights come back this way (each
/// inner step's copy of every weight would otherwise stay alive until the outer backward), as
/// do the decoder's concatenations ([`Tensor::upsample_concat`]) and the outputs of
/// [`Tensor::batch_norm_train_relu`].
pub(crate) struct Remat<T: Float> {
    /// The output's buffer, for as long as anything else holds it.
    pub(crate) out: Weak<Storage<T>>,
    /// Computes the output's elements from the node's parents.
    pub(crate) forward: RematFn<T>,
}

/// What a node keeps for its backward.
pub(crate) struct NodeBody<T: Float> {
    /// The op's inputs: whole tensors where the backward reads their data, handles elsewhere.
    pub(crate) parents: Vec<Tensor<T>>,
    pub(crate) backward: Box<dyn BackwardFn<T>>,
    /// The output's data, kept when the backward reads it.
    pub(crate) out: Option<Arc<Storage<T>>>,
    /// Bit `i` set: parent `i` is read by the backward but kept as a handle, its data made
    /// again before the backward runs ([`Remat`]).
    pub(crate) remat_parents: u32,
    /// The backward reads the output, which the graph recomputes rather than keeps.
    pub(crate) remat_out: bool,
}

impl<T: Float> Node<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, Option<NodeBody<T>>> {
        self.body.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The parents (empty once released).
    pub(crate) fn parents(&self) -> Vec<Tensor<T>> {
        self.lock()
            .as_ref()
            .map(|b| b.parents.clone())
            .unwrap_or_default()
    }
}

/// Which data of an op its backward reads: the graph keeps those and holds the other parents
/// (and the output) as handles without data, as PyTorch's saved tensors do.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Keep {
    /// Bit `i` set: parent `i`'s data is read.
    parents: u32,
    /// The output's data is read.
    pub(crate) out: bool,
}

impl Keep {
    /// Everything (the default for an op that declares nothing).
    pub(crate) const ALL: Keep = Keep {
        parents: u32::MAX,
        out: true,
    };
    /// Every parent, not the output.
    pub(crate) const ALL_PARENTS: Keep = Keep {
        parents: u32::MAX,
        out: false,
    };
    /// Nothing: the backward needs only shapes (sums, shape ops, linear maps).
    pub(crate) const NONE: Keep = Keep {
        parents: 0,
        out: false,
    };

    /// Only the parents at `idx`.
    pub(crate) const fn parents(idx: &[usize]) -> Keep {
        let mut bits = 0u32;
        let mut i = 0;
        while i < idx.len() {
            bits |= 1 << idx[i];
            i += 1;
        }
        Keep {
            parents: bits,
            out: false,
        }
    }

    /// These and the output.
    pub(crate) const fn and_out(self) -> Keep {
        Keep {
            parents: self.parents,
            out: true,
        }
    }

    pub(crate) fn parent(&self, i: usize) -> bool {
        i < 32 && self.parents & (1 << i) != 0
    }
}

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// True when ops record their history (the default); false inside [`no_grad`].
pub fn is_grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Restores the previous grad mode when dropped.
pub struct GradModeGuard {
    prev: bool,
}

impl Drop for GradModeGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.prev));
    }
}

/// Sets grad mode on this thread until the guard is dropped.
pub fn set_grad_enabled(enabled: bool) -> GradModeGuard {
    let prev = GRAD_ENABLED.with(|g| g.replace(enabled));
    GradModeGuard { prev }
}

/// Runs `f` with history recording off: results are constants and no graph is kept.
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _g = set_grad_enabled(false);
    f()
}

/// Options of [`grad`].
pub struct GradOptions<T: Float = f32> {
    /// Record the backward pass so the gradients can be differentiated again.
    pub create_graph: bool,
    /// Return `None` for an input the outputs do not depend on, instead of an error.
    pub allow_unused: bool,
    /// The gradient of each output (a vector-Jacobian product); `None` means ones for a scalar output.
    pub grad_outputs: Option<Vec<Tensor<T>>>,
    /// Free each node's saved data as soon as its backward has run (PyTorch's
    /// `retain_graph=False`): a lower peak, but the graph cannot be differentiated again.
    pub release_graph: bool,
}

impl<T: Float> Default for GradOptions<T> {
    fn default() -> Self {
        GradOptions {
            create_graph: false,
            allow_unused: false,
            grad_outputs: None,
            release_graph: false,
        }
    }
}

impl<T: Float> GradOptions<T> {
    /// Options with `create_graph` set (for higher-order gradients).
    pub fn create_graph() -> Self {
        GradOptions {
            create_graph: true,
            ..Default::default()
        }
    }
}

/// Gradients of the sum of `outputs` with respect to each of `inputs`.
///
/// Like `torch.autograd.grad`: inputs may be leaves or intermediate tensors; gradients that
/// reach a tensor along several paths are summed. With `create_graph` the results are
/// differentiable. An entry is `None` only for an unused input with `allow_unused`.
pub fn grad<T: Float>(
    outputs: &[Tensor<T>],
    inputs: &[Tensor<T>],
    opts: GradOptions<T>,
) -> Result<Vec<Option<Tensor<T>>>> {
    for (i, x) in inputs.iter().enumerate() {
        if !x.requires_grad() {
            return Err(Error::Autograd(format!(
                "input {i} (shape {:?}) does not require gradients; mark it with requires_grad_()",
                x.shape()
            )));
        }
    }
    let seeds: Vec<Tensor<T>> = match opts.grad_outputs {
        Some(g) => {
            if g.len() != outputs.len() {
                return Err(Error::Autograd(format!(
                    "{} grad_outputs given for {} outputs",
                    g.len(),
                    outputs.len()
                )));
            }
            for (o, go) in outputs.iter().zip(&g) {
                if o.shape() != go.shape() {
                    return Err(Error::shape(
                        "grad",
                        format!(
                            "grad_output of shape {:?} for an output of shape {:?}",
                            go.shape(),
                            o.shape()
                        ),
                    ));
                }
            }
            g
        }
        None => outputs
            .iter()
            .map(|o| {
                if o.numel() != 1 {
                    Err(Error::Autograd(format!(
                        "grad of a non-scalar output (shape {:?}) needs grad_outputs",
                        o.shape()
                    )))
                } else {
                    Ok(Tensor::ones(o.shape()))
                }
            })
            .collect::<Result<_>>()?,
    };

    for o in outputs {
        if let Some(n) = o.0.node.as_ref().filter(|n| n.lock().is_none()) {
            return Err(freed(n.op));
        }
    }
    // Topological order (parents before children) of everything that requires grad, as
    // handles: the order itself keeps no data alive.
    let mut order = topo_order(outputs);
    let input_ids: HashSet<usize> = inputs.iter().map(|t| t.id()).collect();
    // A node matters only if some input is at or above it.
    let mut leads: HashSet<usize> = HashSet::new();
    for t in &order {
        let up = input_ids.contains(&t.id())
            || t.0
                .node
                .as_ref()
                .is_some_and(|n| n.parents().iter().any(|p| leads.contains(&p.id())));
        if up {
            leads.insert(t.id());
        }
    }

    let _mode = crate::autograd::set_grad_enabled(opts.create_graph);
    let mut grads: HashMap<usize, Tensor<T>> = HashMap::new();
    for (o, s) in outputs.iter().zip(seeds) {
        if leads.contains(&o.id()) {
            accumulate(&mut grads, o.id(), s)?;
        }
    }
    let release = opts.release_graph && !opts.create_graph;
    let mut remat = RematBuffers::new(&order, &leads);
    // The rematerialized parents of the node last visited, released at the next one.
    let mut reads: Vec<usize> = Vec::new();
    while let Some(t) = order.pop() {
        remat.release(std::mem::take(&mut reads));
        let Some(node) = t.0.node.as_ref() else {
            continue;
        };
        if !leads.contains(&t.id()) {
            continue;
        }
        reads = RematBuffers::reads_of(&t);
        let g = if input_ids.contains(&t.id()) {
            grads.get(&t.id()).cloned()
        } else {
            grads.remove(&t.id())
        };
        let Some(g) = g else { continue };
        // Accumulation and bookkeeping since the last op built.
        crate::profile::lap("autograd");
        let (parents, pg) = {
            let mut body = node.lock();
            let Some(b) = body.as_ref() else {
                return Err(freed(node.op));
            };
            // An input whose parents lead to no other input: nothing to pass down.
            if !b.parents.iter().any(|p| leads.contains(&p.id())) {
                continue;
            }
            let out = match (&b.out, t.is_handle()) {
                (Some(s), true) => t.with_storage(s.clone()),
                _ if b.remat_out => remat.output(&t, &b.parents)?,
                _ => t.clone(),
            };
            let pg = if b.remat_parents == 0 {
                (b.backward)(&g, &b.parents, &out)?
            } else {
                let ps = remat.parents(&b.parents, b.remat_parents)?;
                (b.backward)(&g, &ps, &out)?
            };
            debug_assert_eq!(
                pg.len(),
                b.parents.len(),
                "backward of {} returned wrong arity",
                node.op
            );
            let parents = if release {
                body.take().map(|b| b.parents).unwrap_or_default()
            } else {
                b.parents.clone()
            };
            (parents, pg)
        };
        for (p, gp) in parents.iter().zip(pg) {
            let Some(gp) = gp else { continue };
            if !leads.contains(&p.id()) {
                continue;
            }
            if gp.shape() != p.shape() {
                return Err(Error::Autograd(format!(
                    "backward of {} gave a gradient of shape {:?} for a parent of shape {:?}",
                    node.op,
                    gp.shape(),
                    p.shape()
                )));
            }
            accumulate(&mut grads, p.id(), gp)?;
        }
    }
    inputs
        .iter()
        .enumerate()
        .map(|(i, x)| match grads.get(&x.id()) {
            Some(g) => Ok(Some(g.clone())),
            None if opts.allow_unused => Ok(None),
            None => Err(Error::Autograd(format!(
                "input {i} (shape {:?}) was not used to compute the outputs; pass allow_unused",
                x.shape()
            ))),
        })
        .collect()
}

/// The buffers one [`grad`] pass makes again ([`Remat`]). A buffer made for one node is
/// kept for the next node that reads it only if that node comes within [`REMAT_REUSE`] nodes,
/// else dropped and made again then: kept from first reader to last, they held two steps'
/// fast weights at once (105 MiB of the 128x160 MAML++ peak).
struct RematBuffers<T: Float> {
    bufs: HashMap<usize, Arc<Storage<T>>>,
    /// For each rematerialized tensor, the positions (in the pass, last first) of the nodes
    /// still to read it.
    readers: HashMap<usize, Vec<usize>>,
}

/// How many nodes ahead a rematerialized buffer's next reader may be for the buffer to be
/// kept until then. In the 128x160 MAML++ outer pass (~1,600 nodes), 256 gave 991
/// recomputations and the lowest peak; 64 gave 1249, 1024 gave 533 but 90 MiB more peak RSS
/// (docs/engine.md).
const REMAT_REUSE: usize = 256;

impl<T: Float> RematBuffers<T> {
    fn new(order: &[Tensor<T>], leads: &HashSet<usize>) -> Self {
        let mut readers: HashMap<usize, Vec<usize>> = HashMap::new();
        // Nodes run from the end of `order`: positions ascending here, so each list ends
        // with its first reader.
        for (pos, t) in order.iter().enumerate() {
            if !leads.contains(&t.id()) {
                continue;
            }
            for id in Self::reads_of(t) {
                readers.entry(id).or_default().push(pos);
            }
        }
        RematBuffers {
            bufs: HashMap::new(),
            readers,
        }
    }

    /// The ids of what the backward of `t`'s node reads and the graph recomputes: parents,
    /// and `t` itself.
    fn reads_of(t: &Tensor<T>) -> Vec<usize> {
        let Some(node) = t.0.node.as_ref() else {
            return Vec::new();
        };
        match node.lock().as_ref() {
            Some(b) if b.remat_parents != 0 || b.remat_out => (b.parents.iter().enumerate())
                .filter(|(i, _)| *i < 32 && b.remat_parents & (1 << i) != 0)
                .map(|(_, p)| p.id())
                .chain(b.remat_out.then(|| t.id()))
                .collect(),
            _ => Vec::new(),
        }
    }

    /// A node that read `ids` has run: a buffer stays only for a next reader within reach.
    fn release(&mut self, ids: Vec<usize>) {
        for id in ids {
            let Some(list) = self.readers.get_mut(&id) else {
                continue;
            };
            let this = list.pop();
            match (this, list.last()) {
                (Some(p), Some(&next)) if p - next <= REMAT_REUSE => {}
                _ => {
                    self.bufs.remove(&id);
                }
            }
            if list.is_empty() {
                self.readers.remove(&id);
            }
        }
    }

    /// `parents` with the data of those in `mask` made again.
    fn parents(&mut self, parents: &[Tensor<T>], mask: u32) -> Result<Vec<Tensor<T>>> {
        (parents.iter().enumerate())
            .map(|(i, p)| {
                if i < 32 && mask & (1 << i) != 0 {
                    self.get(p, true)
                } else {
                    Ok(p.clone())
                }
            })
            .collect()
    }

    /// `p` with its data: its own, the caller's buffer while it lives, this pass's copy, or
    /// the forward run again (kept for the pass's other readers when `keep`; a parent made
    /// again only to make `p` is not kept).
    fn get(&mut self, p: &Tensor<T>, keep: bool) -> Result<Tensor<T>> {
        if !p.is_handle() {
            return Ok(p.clone());
        }
        let node = p.0.node.as_ref();
        let Some((node, r)) = node.and_then(|n| n.remat.as_ref().map(|r| (n, r))) else {
            return Err(Error::Autograd(format!(
                "internal error: the graph kept no data for a tensor of shape {:?} made by {}",
                p.shape(),
                p.op_name().unwrap_or("a leaf")
            )));
        };
        if let Some(s) = self.held(p, r) {
            return Ok(p.with_storage(s));
        }
        let parents = match node.lock().as_ref() {
            Some(b) => b.parents.clone(),
            None => return Err(freed(node.op)),
        };
        self.make(p, r, &parents, keep)
    }

    /// The output `t` of the node whose backward is about to run, with its data, from that
    /// node's `parents` (its body is locked by the caller).
    fn output(&mut self, t: &Tensor<T>, parents: &[Tensor<T>]) -> Result<Tensor<T>> {
        let r = t.0.node.as_ref().and_then(|n| n.remat.as_ref());
        let r = r.ok_or_else(|| {
            Error::Autograd("internal error: an output marked recomputed has no forward".into())
        })?;
        match self.held(t, r) {
            Some(s) => Ok(t.with_storage(s)),
            None => self.make(t, r, parents, true),
        }
    }

    /// `p`'s buffer without recomputing it: the caller's while it lives, or this pass's copy.
    fn held(&self, p: &Tensor<T>, r: &Remat<T>) -> Option<Arc<Storage<T>>> {
        r.out.upgrade().or_else(|| self.bufs.get(&p.id()).cloned())
    }

    /// `p` made again by `r`'s forward from its node's `parents` (kept for this pass's next
    /// reader when `keep`).
    fn make(
        &mut self,
        p: &Tensor<T>,
        r: &Remat<T>,
        parents: &[Tensor<T>],
        keep: bool,
    ) -> Result<Tensor<T>> {
        let ps = (parents.iter())
            .map(|q| self.get(q, false))
            .collect::<Result<Vec<_>>>()?;
        crate::profile::lap("autograd");
        let s = Arc::new(Storage::new((r.forward)(&ps)?));
        crate::profile::lap("rematerialize");
        if keep {
            self.bufs.insert(p.id(), s.clone());
        }
        Ok(p.with_storage(s))
    }
}

fn freed(op: &str) -> Error {
    Error::Autograd(format!(
        "the graph through `{op}` was already freed by a grad with release_graph; \
         differentiate it once, or leave release_graph off"
    ))
}

/// Like [`grad`] with `allow_unused`, giving zeros for unused inputs.
pub fn grad_or_zeros<T: Float>(
    outputs: &[Tensor<T>],
    inputs: &[Tensor<T>],
    create_graph: bool,
) -> Result<Vec<Tensor<T>>> {
    let g = grad(
        outputs,
        inputs,
        GradOptions {
            create_graph,
            allow_unused: true,
            grad_outputs: None,
            release_graph: false,
        },
    )?;
    Ok(g.into_iter()
        .zip(inputs)
        .map(|(g, x)| g.unwrap_or_else(|| x.zeros_like()))
        .collect())
}

fn accumulate<T: Float>(
    grads: &mut HashMap<usize, Tensor<T>>,
    id: usize,
    g: Tensor<T>,
) -> Result<()> {
    let v = match grads.remove(&id) {
        Some(mut prev) => {
            // Without a graph to record, into the earlier sum's own buffer when nothing else
            // holds it (no new buffer, whose pages the kernel would zero first).
            let in_place = !g.requires_grad() && prev.shape() == g.shape();
            match prev.unshared_data_mut().filter(|_| in_place) {
                Some(dst) => {
                    crate::ops::add_assign(dst, g.data());
                    crate::profile::lap("add_assign");
                    prev
                }
                None => prev.add(&g)?,
            }
        }
        None => g,
    };
    grads.insert(id, v);
    Ok(())
}

fn topo_order<T: Float>(outputs: &[Tensor<T>]) -> Vec<Tensor<T>> {
    let mut order = Vec::new();
    let mut seen: HashSet<usize> = HashSet::new();
    // Iterative post-order DFS: (tensor, parents already pushed?)
    let mut stack: Vec<(Tensor<T>, bool)> = outputs
        .iter()
        .filter(|o| o.requires_grad())
        .map(|o| (o.clone(), false))
        .collect();
    while let Some((t, expanded)) = stack.pop() {
        if expanded {
            order.push(t.handle());
            continue;
        }
        if !seen.insert(t.id()) {
            continue;
        }
        stack.push((t.clone(), true));
        if let Some(n) = t.0.node.as_ref() {
            for p in &n.parents() {
                if p.requires_grad() && !seen.contains(&p.id()) {
                    stack.push((p.clone(), false));
                }
            }
        }
    }
    order
}

/// One row of [`graph_census`]: the buffers a graph keeps alive that one kind of op made.
#[derive(Clone, Debug, PartialEq)]
pub struct CensusRow {
    /// The op that made the buffers (`leaf` for tensors made outside any op).
    pub op: &'static str,
    /// Distinct buffers.
    pub buffers: usize,
    /// Their bytes.
    pub bytes: usize,
}

/// The tensor buffers reachable from `outputs` through the graph (each counted once, by the
/// op that made it), largest first: what a graph holds in memory, op by op. Data that backward
/// rules capture besides their parents (small statistics, say) is not counted.
pub fn graph_census<T: Float>(outputs: &[Tensor<T>]) -> Vec<CensusRow> {
    let mut seen_t: HashSet<usize> = HashSet::new();
    let mut seen_buf: HashSet<usize> = HashSet::new();
    let mut rows: HashMap<&'static str, (usize, usize)> = HashMap::new();
    let mut stack: Vec<Tensor<T>> = outputs.to_vec();
    while let Some(t) = stack.pop() {
        if !seen_t.insert(t.id()) {
            continue;
        }
        let kept_out =
            t.0.node
                .as_ref()
                .and_then(|n| n.lock().as_ref().and_then(|b| b.out.clone()));
        if let Some(s) = t.0.storage.clone().or(kept_out) {
            if seen_buf.insert(Arc::as_ptr(&s) as usize) {
                let r = rows.entry(t.op_name().unwrap_or("leaf")).or_default();
                r.0 += 1;
                r.1 += t.numel() * std::mem::size_of::<T>();
            }
        }
        if let Some(n) = t.0.node.as_ref() {
            stack.extend(n.parents());
        }
    }
    let mut out: Vec<CensusRow> = rows
        .into_iter()
        .map(|(op, (buffers, bytes))| CensusRow { op, buffers, bytes })
        .collect();
    out.sort_by(|a, b| b.bytes.cmp(&a.bytes).then(a.op.cmp(b.op)));
    out
}
