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
    /// The elements are `data[off..off + len]` (`off > 0` only for [`Aligned`] buffers).
    off: usize,
    len: usize,
}

/// A zeroed buffer whose first element sits on a 64-byte boundary (one cache line, one AVX-512
/// vector), for kernel outputs: a kernel's vector stores into a 16-byte-aligned `Vec` split two
/// lines each. Turn it into a tensor's storage with [`Storage::from_aligned`].
#[derive(Debug)]
pub struct Aligned<T> {
    data: Vec<T>,
    off: usize,
    len: usize,
}

/// Byte alignment of [`Aligned`] buffers.
const ALIGN: usize = 64;

impl<T: Copy + Send + Sync> Aligned<T> {
    /// `len` copies of `value`, written in parallel chunks of `chunk` elements.
    pub fn filled(len: usize, value: T, chunk: usize) -> Self {
        use rayon::prelude::*;
        let pad = ALIGN.div_ceil(std::mem::size_of::<T>().max(1));
        let mut data: Vec<T> = Vec::with_capacity(len + pad);
        let off = data.as_ptr().align_offset(ALIGN).min(pad);
        let spare = &mut data.spare_capacity_mut()[..off + len];
        for x in &mut spare[..off] {
            x.write(value);
        }
        spare[off..].par_chunks_mut(chunk.max(1)).for_each(|c| {
            c.iter_mut().for_each(|x| {
                x.write(value);
            })
        });
        // SAFETY: the first off + len elements were written above.
        unsafe { data.set_len(off + len) };
        Aligned { data, off, len }
    }

    /// The elements.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data[self.off..self.off + self.len]
    }
}

impl<T> Storage<T> {
    /// Wraps a vector, counting it as live.
    pub fn new(data: Vec<T>) -> Self {
        let len = data.len();
        Self::count(Storage { data, off: 0, len })
    }

    /// Wraps an aligned buffer, counting it as live.
    pub fn from_aligned(a: Aligned<T>) -> Self {
        Self::count(Storage {
            data: a.data,
            off: a.off,
            len: a.len,
        })
    }

    fn count(self) -> Self {
        LIVE_BUFFERS.fetch_add(1, Ordering::SeqCst);
        LIVE_BYTES.fetch_add(
            (self.len * std::mem::size_of::<T>()) as i64,
            Ordering::SeqCst,
        );
        self
    }

    /// The elements.
    pub fn as_slice(&self) -> &[T] {
        &self.data[self.off..self.off + self.len]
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
    fn aligned_buffers_start_on_a_line_and_hold_their_values() {
        for len in [0, 1, 17, 100_000] {
            let mut a = Aligned::<f32>::filled(len, 0.0, 4096);
            assert_eq!(a.as_mut_slice().len(), len);
            assert_eq!(a.as_mut_slice().as_ptr() as usize % ALIGN, 0, "len {len}");
            a.as_mut_slice()
                .iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = i as f32);
            let s = Storage::from_aligned(a);
            assert!(s.as_slice().iter().enumerate().all(|(i, &x)| x == i as f32));
        }
        let z = Aligned::<f64>::filled(1000, 0.0, 64);
        let s = Storage::from_aligned(z);
        assert!(s.as_slice().iter().all(|&x| x == 0.0));
        assert_eq!(s.as_slice().as_ptr() as usize % ALIGN, 0);
    }
}
