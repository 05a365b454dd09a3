//! Reference-counted tensor buffers, with a live-buffer counter for memory tests.

use std::sync::atomic::{AtomicI64, Ordering};

static LIVE_BUFFERS: AtomicI64 = AtomicI64::new(0);
static LIVE_BYTES: AtomicI64 = AtomicI64::new(0);

/// Number of tensor buffers alive now and their total bytes (process-wide).
///
/// Every [`Storage`] counts itself in on creation and out on drop, so a test can assert that a
/// training loop does not leak graph memory.
pub fn live_buffers() -> (i64, i64) {
    (
        LIVE_BUFFERS.load(Ordering::SeqCst),
        LIVE_BYTES.load(Ordering::SeqCst),
    )
}

/// A contiguous, immutable buffer of elements; tensors share it through an `Arc`.
pub struct Storage<T> {
    data: Vec<T>,
}

impl<T> Storage<T> {
    /// Wraps a vector, counting it as live.
    pub fn new(data: Vec<T>) -> Self {
        LIVE_BUFFERS.fetch_add(1, Ordering::SeqCst);
        LIVE_BYTES.fetch_add(
            (data.len() * std::mem::size_of::<T>()) as i64,
            Ordering::SeqCst,
        );
        Storage { data }
    }

    /// The elements.
    pub fn as_slice(&self) -> &[T] {
        &self.data
    }
}

impl<T> Drop for Storage<T> {
    fn drop(&mut self) {
        LIVE_BUFFERS.fetch_sub(1, Ordering::SeqCst);
        LIVE_BYTES.fetch_sub(
            (self.data.len() * std::mem::size_of::<T>()) as i64,
            Ordering::SeqCst,
        );
    }
}
