//! Reusable f32 scratch buffers for the large per-call temporaries of the convolutions.
//!
//! A fresh multi-megabyte `Vec` per call costs page faults (the kernel zeroes every new page),
//! which showed up as ~8 % of a convolution's time; buffers taken here come back dirty.

use std::cell::RefCell;

/// Buffers kept per thread at most; the smallest are dropped first beyond this.
const KEEP: usize = 6;

/// Elements kept per thread at most (64 MiB of f32).
const KEEP_ELEMS: usize = 16 << 20;

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// A pooled buffer: `len` elements starting at a 64-byte boundary of its allocation (so that
/// no vector load of a packed panel splits two cache lines, see [`crate::aligned`]).
pub(crate) type Buf<T = f32> = crate::aligned::Aligned<T>;

/// Where `len` elements start at a 64-byte boundary of `v`'s allocation, if they fit.
fn aligned_start(v: &Vec<f32>, len: usize) -> Option<usize> {
    Buf::<f32>::start_in(v, v.capacity(), len)
}

/// A buffer of `len` elements with unspecified contents (whatever an earlier user left),
/// starting at a 64-byte boundary.
///
/// Reuses the smallest pooled buffer that holds `len` aligned elements (without touching its
/// memory: every pooled buffer was zero-initialised over its whole capacity when it was made),
/// else allocates a fresh zeroed one (`calloc`: pages are zeroed lazily by the kernel).
/// Buffers are never grown in place, which would copy and zero-fill megabytes on every size
/// change.
pub(crate) fn take(len: usize) -> Buf {
    let reused = POOL.with(|p| {
        let mut p = p.borrow_mut();
        let best = (0..p.len())
            .filter(|&i| aligned_start(&p[i], len).is_some())
            .min_by_key(|&i| p[i].capacity());
        best.map(|i| p.swap_remove(i))
    });
    let mut v = match reused {
        Some(v) => v,
        None => {
            let v = vec![0.0f32; len + Buf::<f32>::PAD];
            debug_assert_eq!(v.capacity(), len + Buf::<f32>::PAD);
            v
        }
    };
    let off = aligned_start(&v, len).expect("a buffer padded by one alignment holds len");
    // SAFETY: off + len <= capacity, and all capacity elements were initialised when the
    // buffer was allocated (vec! above makes capacity == len + PAD) and never de-initialised (f32
    // has no drop, and truncation does not uninitialise memory).
    unsafe { v.set_len(off + len) };
    let b = Buf { v, off, len };
    // The kernels' own tests get NaN-poisoned buffers, so a read before a write shows.
    #[cfg(test)]
    let b = {
        let mut b = b;
        b.fill(f32::NAN);
        b
    };
    b
}

/// [`take`], zeroed in parallel: for buffers that are accumulated into (weight-sized
/// megabytes deep in the net, where a serial fill would idle the other cores).
pub(crate) fn take_zeroed(len: usize) -> Buf {
    use rayon::prelude::*;
    let mut v = take(len);
    v.par_chunks_mut(1 << 14).for_each(|c| c.fill(0.0));
    v
}

/// Returns a buffer to this thread's pool.
pub(crate) fn give(b: Buf) {
    let v = b.v;
    POOL.with(|p| {
        let mut p = p.borrow_mut();
        // Only buffers made by take (initialised over their whole capacity) may come back.
        if v.capacity() == 0 {
            return;
        }
        p.push(v);
        if p.len() > KEEP {
            // Drop the smallest: large buffers are the expensive ones to make again.
            let i = (0..p.len()).min_by_key(|&i| p[i].capacity()).unwrap_or(0);
            p.swap_remove(i);
        }
        // Bound what a thread holds on to (peak memory), dropping the largest first.
        while p.iter().map(|v| v.capacity()).sum::<usize>() > KEEP_ELEMS {
            let i = (0..p.len()).max_by_key(|&i| p[i].capacity()).unwrap_or(0);
            p.swap_remove(i);
        }
    });
}

/// [`take`] for any [`crate::Float`]: pooled when `T` is f32, a fresh zeroed (unaligned)
/// buffer otherwise. Callers must write every element before reading it.
pub(crate) fn take_any<T: crate::Float>(len: usize) -> Buf<T> {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        let Buf { v, off, len } = take(len);
        let v = std::mem::ManuallyDrop::new(v);
        // SAFETY: T is f32 (same type, same layout); the original Vec is not dropped.
        let v = unsafe { Vec::from_raw_parts(v.as_ptr() as *mut T, v.len(), v.capacity()) };
        Buf { v, off, len }
    } else {
        Buf {
            v: vec![T::ZERO; len],
            off: 0,
            len,
        }
    }
}

/// [`give`] for a buffer from [`take_any`].
pub(crate) fn give_any<T: crate::Float>(b: Buf<T>) {
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        let Buf { v, off, len } = b;
        let v = std::mem::ManuallyDrop::new(v);
        // SAFETY: T is f32 (same type, same layout); the original Vec is not dropped.
        let v = unsafe { Vec::from_raw_parts(v.as_ptr() as *mut f32, v.len(), v.capacity()) };
        give(Buf { v, off, len });
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn buffers_are_reused_and_sized() {
        let v = super::take(1000);
        assert_eq!(v.len(), 1000);
        let ptr = v.as_ptr();
        assert_eq!(ptr as usize % crate::aligned::ALIGN, 0, "aligned start");
        super::give(v);
        let w = super::take(500);
        assert_eq!((w.len(), w.as_ptr()), (500, ptr));
        let big = super::take(5000);
        assert_eq!(big.len(), 5000);
        super::give(w);
        super::give(big);
    }
}
