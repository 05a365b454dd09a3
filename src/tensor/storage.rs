//! Reference-counted tensor buffers, with a live-buffer counter for memory tests.

use furrow_kernels::Aligned;
use std::sync::atomic::{AtomicI64, Ordering};

static LIVE_BUFFERS: AtomicI64 = AtomicI64::new(0);
static LIVE_BYTES: AtomicI64 = AtomicI64::new(0);
static PEAK_BYTES: AtomicI64 = AtomicI64::new(0);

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

/// The most bytes of tensor buffers alive at once since the last [`reset_peak_live_bytes`].
///
/// A measure of a graph's memory that does not depend on the allocator (unlike peak RSS).
pub fn peak_live_bytes() -> i64 {
    PEAK_BYTES.load(Ordering::SeqCst)
}

/// Starts a new [`peak_live_bytes`] window at the bytes alive now.
pub fn reset_peak_live_bytes() {
    PEAK_BYTES.store(LIVE_BYTES.load(Ordering::SeqCst), Ordering::SeqCst);
}

/// A contiguous, immutable buffer of elements; tensors share it through an `Arc`.
pub struct Storage<T> {
    data: Vec<T>,
    /// The elements are `data[off..off + len]` (`off > 0` only for [`Aligned`] buffers).
    off: usize,
    len: usize,
}

impl<T> Storage<T> {
    /// Wraps a vector, counting it as live.
    pub fn new(data: Vec<T>) -> Self {
        let len = data.len();
        Self::count(Storage { data, off: 0, len })
    }

    /// Wraps an aligned buffer (a kernel's output), counting it as live.
    pub fn from_aligned(a: Aligned<T>) -> Self {
        let (data, off, len) = a.into_parts();
        Self::count(Storage { data, off, len })
    }

    fn count(self) -> Self {
        LIVE_BUFFERS.fetch_add(1, Ordering::SeqCst);
        let bytes = (self.len * std::mem::size_of::<T>()) as i64;
        let now = LIVE_BYTES.fetch_add(bytes, Ordering::SeqCst) + bytes;
        PEAK_BYTES.fetch_max(now, Ordering::SeqCst);
        self
    }

    /// The elements.
    pub fn as_slice(&self) -> &[T] {
        &self.data[self.off..self.off + self.len]
    }

    /// The elements, writable (crate use: a buffer no tensor shares, see
    /// [`crate::Tensor::unshared_data_mut`]).
    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data[self.off..self.off + self.len]
    }
}

impl<T> Drop for Storage<T> {
    fn drop(&mut self) {
        LIVE_BUFFERS.fetch_sub(1, Ordering::SeqCst);
        LIVE_BYTES.fetch_sub(
            (self.len * std::mem::size_of::<T>()) as i64,
            Ordering::SeqCst,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn storage_from_an_aligned_buffer_keeps_its_elements_and_alignment() {
        // (Aligned::filled itself is tested in furrow-kernels.)
        for len in [0, 17, 100_000] {
            let mut a = Aligned::<f32>::filled(len, 0.0, 4096);
            let vals = a.as_mut_slice();
            vals.iter_mut().enumerate().for_each(|(i, x)| *x = i as f32);
            let s = Storage::from_aligned(a);
            assert_eq!(s.as_slice().len(), len);
            assert_eq!(s.as_slice().as_ptr() as usize % 64, 0, "len {len}");
            assert!(s.as_slice().iter().enumerate().all(|(i, &x)| x == i as f32));
        }
    }
}
