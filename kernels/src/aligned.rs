//! Buffers whose first element sits on a 64-byte boundary (one cache line, one AVX-512 vector).
//!
//! The allocator aligns to 16 bytes; a packed panel or an output that starts 16 bytes into a
//! line makes every vector access of it split two lines.
//! The kernels' pooled scratch buffers (the private `scratch` module) and the engine's
//! convolution outputs are both of this type.

use rayon::prelude::*;

/// Byte alignment of [`Aligned`] buffers.
pub const ALIGN: usize = 64;

/// `len` elements starting at the first 64-byte boundary of a slightly larger `Vec`.
#[derive(Debug)]
pub struct Aligned<T> {
    pub(crate) v: Vec<T>,
    pub(crate) off: usize,
    pub(crate) len: usize,
}

impl<T> Default for Aligned<T> {
    fn default() -> Self {
        Self {
            v: Vec::new(),
            off: 0,
            len: 0,
        }
    }
}

impl<T> std::ops::Deref for Aligned<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.v[self.off..self.off + self.len]
    }
}

impl<T> std::ops::DerefMut for Aligned<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.v[self.off..self.off + self.len]
    }
}

impl<T> Aligned<T> {
    /// Spare elements allocated past `len`, so an aligned start always fits.
    pub(crate) const PAD: usize = ALIGN.div_ceil(if std::mem::size_of::<T>() == 0 {
        1
    } else {
        std::mem::size_of::<T>()
    });

    /// Where `len` elements can start at an [`ALIGN`] boundary of `v`'s allocation, if they fit.
    pub(crate) fn start_in(v: &[T], capacity: usize, len: usize) -> Option<usize> {
        let off = v.as_ptr().align_offset(ALIGN);
        (off.saturating_add(len) <= capacity).then_some(off)
    }

    /// The elements.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        self
    }

    /// The allocation, the offset of the first element in it, and the element count.
    pub fn into_parts(self) -> (Vec<T>, usize, usize) {
        (self.v, self.off, self.len)
    }
}

impl<T: Copy + Send + Sync> Aligned<T> {
    /// `len` copies of `value`, written in parallel chunks of `chunk` elements (a serial fill
    /// of a reused heap block is a memset on one core).
    pub fn filled(len: usize, value: T, chunk: usize) -> Self {
        let pad = Self::PAD;
        let mut v: Vec<T> = Vec::with_capacity(len + pad);
        let off = Self::start_in(&v, v.capacity(), len).unwrap_or(0).min(pad);
        let spare = &mut v.spare_capacity_mut()[..off + len];
        for x in &mut spare[..off] {
            x.write(value);
        }
        spare[off..].par_chunks_mut(chunk.max(1)).for_each(|c| {
            c.iter_mut().for_each(|x| {
                x.write(value);
            })
        });
        // SAFETY: the first off + len elements were written above.
        unsafe { v.set_len(off + len) };
        Aligned { v, off, len }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filled_buffers_start_on_a_line_and_hold_their_values() {
        for len in [0, 1, 17, 100_000] {
            let mut a = Aligned::<f32>::filled(len, 0.0, 4096);
            assert_eq!(a.len(), len);
            assert_eq!(a.as_ptr() as usize % ALIGN, 0, "len {len}");
            assert!(a.iter().all(|&x| x == 0.0));
            a.iter_mut().enumerate().for_each(|(i, x)| *x = i as f32);
            assert!(a.iter().enumerate().all(|(i, &x)| x == i as f32));
        }
        let z = Aligned::<f64>::filled(1000, 2.5, 64);
        assert!(z.iter().all(|&x| x == 2.5));
        assert_eq!(z.as_ptr() as usize % ALIGN, 0);
    }
}
