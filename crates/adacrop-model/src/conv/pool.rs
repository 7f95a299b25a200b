//! Reused scratch buffers of the flex convolution kernels.
//!
//! Every training step needs the same large temporaries (the padded, channels-last operands
//! and the GEMM outputs of [`super::kernels`] and [`super::upconv`], 10-140 MB each at the
//! decoder's sizes). Freshly
//! allocated, each one cost page faults (glibc serves allocations above its mmap threshold,
//! at most 32 MiB, from new pages) or a `memset`; together these were about 9 % of a `perf`
//! profile of the decoder's training step. Buffers given back here are handed out again by the
//! next request of a similar size.
//!
//! A buffer from [`take`] has **unspecified contents** (stale values of an earlier use, or
//! zeros): every caller writes all of it that it reads. The pool holds at most [`MAX_BYTES`]
//! (the oldest buffers go first), and only buffers of at least [`MIN_LEN`] floats (smaller
//! ones are cheap to allocate); in this crate's unit tests every buffer goes through it, so
//! that the kernels' tests run on dirty buffers.

use std::sync::{Mutex, MutexGuard};

/// The most bytes the pool keeps.
pub(crate) const MAX_BYTES: usize = 1 << 30;

/// The smallest buffer (in floats) worth pooling: 1 MiB (every buffer in unit tests).
pub(crate) const MIN_LEN: usize = if cfg!(test) { 1 } else { 1 << 18 };

/// Free buffers, oldest first.
static FREE: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

fn free_list() -> MutexGuard<'static, Vec<Vec<f32>>> {
    // A panic while the lock was held leaves a list of valid buffers: keep using it.
    FREE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A buffer of `len` floats with unspecified contents (see the module documentation): the
/// smallest free one that holds `len` without wasting more than half of it, or a new one.
pub(crate) fn take(len: usize) -> Vec<f32> {
    if len < MIN_LEN {
        return vec![0.0; len];
    }
    let reused = {
        let mut free = free_list();
        let best = free
            .iter()
            .enumerate()
            .filter(|(_, b)| b.capacity() >= len && b.capacity() <= 2 * len)
            .min_by_key(|(_, b)| b.capacity())
            .map(|(i, _)| i);
        best.map(|i| free.remove(i))
    };
    match reused {
        Some(mut buffer) => {
            // Within the capacity: no reallocation; only a grown tail is written (zeros).
            buffer.resize(len, 0.0);
            buffer
        }
        None => vec![0.0; len],
    }
}

/// Gives `buffer` back for a later [`take`].
pub(crate) fn give(buffer: Vec<f32>) {
    if buffer.capacity() < MIN_LEN {
        return;
    }
    let mut free = free_list();
    free.push(buffer);
    let mut bytes: usize = free.iter().map(|b| b.capacity() * 4).sum();
    while bytes > MAX_BYTES && !free.is_empty() {
        bytes -= free.remove(0).capacity() * 4;
    }
}

/// A buffer from [`take`] that goes back to the pool when dropped (the kernels' operands that
/// outlive one call: the padded and channels-last batches a forward keeps for its backward).
pub(crate) struct Pooled(pub(crate) Vec<f32>);

impl Drop for Pooled {
    fn drop(&mut self) {
        give(std::mem::take(&mut self.0));
    }
}

impl std::ops::Deref for Pooled {
    type Target = Vec<f32>;

    fn deref(&self) -> &Vec<f32> {
        &self.0
    }
}

impl std::ops::DerefMut for Pooled {
    fn deref_mut(&mut self) -> &mut Vec<f32> {
        &mut self.0
    }
}

impl std::fmt::Debug for Pooled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pooled({} floats)", self.0.len())
    }
}

/// Fills the pool with NaN-filled buffers of the given lengths, so that a test that reads a
/// value its kernel did not write fails.
#[cfg(test)]
pub(crate) fn poison(lengths: &[usize]) {
    for &len in lengths {
        give(vec![f32::NAN; len]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_given_buffer_is_taken_again_and_resized() {
        // A size no other test comes near, so that parallel tests do not take it first.
        let len = 30_000_000;
        let mut buffer = vec![1.5f32; len];
        let ptr = buffer.as_mut_ptr();
        give(buffer);
        let again = take(len - 3);
        assert_eq!(again.len(), len - 3);
        assert_eq!(again.as_ptr(), ptr.cast_const());
        give(again);
        let grown = take(len);
        assert_eq!(grown.len(), len);
        assert_eq!(grown.as_ptr(), ptr.cast_const());
    }

    #[test]
    fn a_much_larger_buffer_is_not_used_for_a_small_request() {
        let big = vec![0.0f32; 12_345_678];
        let ptr = big.as_ptr();
        give(big);
        let small = take(1_000);
        assert_ne!(small.as_ptr(), ptr);
        assert_eq!(small.len(), 1_000);
    }
}
