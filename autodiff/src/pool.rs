//! Recycled storage for large tensors.
//!
//! A fresh multi-megabyte `Vec` is mapped lazily by the OS: the first write to each 4 KB page
//! faults and the kernel zeroes it, a measurable share of a large GEMM's time
//! (docs/performance.md, "autodiff/src/pool.rs"). A training step or an inference pass allocates
//! the same sizes every time, so dropped large buffers are kept here and handed out again; small
//! ones are left to the allocator, which already reuses them.

use std::sync::Mutex;

/// Buffers shorter than this (256 KB of f32) are never pooled.
pub const MIN_POOLED_LEN: usize = 1 << 16;
/// Most bytes the pool holds by default; past it the oldest buffers are freed. Idle pooled
/// buffers count in the resident memory, so a process that cares more about peak memory than
/// about page faults lowers the cap with [`set_max_bytes`] (what that saves:
/// docs/performance.md, `pool.rs`).
pub const MAX_POOLED_BYTES: usize = 2 << 30;

struct Pool {
    /// Free buffers, oldest first.
    free: Vec<Vec<f32>>,
    bytes: usize,
    max_bytes: usize,
}

impl Pool {
    const fn new(max_bytes: usize) -> Pool {
        Pool {
            free: Vec::new(),
            bytes: 0,
            max_bytes,
        }
    }

    /// A buffer able to hold `len` values without wasting more than as much again, if any.
    fn take(&mut self, len: usize) -> Option<Vec<f32>> {
        if len < MIN_POOLED_LEN {
            return None;
        }
        let best = (self.free.iter().enumerate())
            .filter(|(_, v)| v.capacity() >= len && v.capacity() <= 2 * len)
            .min_by_key(|(_, v)| v.capacity())
            .map(|(i, _)| i)?;
        let v = self.free.remove(best);
        self.bytes -= 4 * v.capacity();
        Some(v)
    }

    fn give(&mut self, v: Vec<f32>) {
        let bytes = 4 * v.capacity();
        if v.capacity() < MIN_POOLED_LEN || bytes > self.max_bytes {
            return;
        }
        self.bytes += bytes;
        self.free.push(v);
        self.trim();
    }

    /// Frees the oldest buffers until the pool is within its cap.
    fn trim(&mut self) {
        while self.bytes > self.max_bytes {
            let oldest = self.free.remove(0);
            self.bytes -= 4 * oldest.capacity();
        }
    }
}

static POOL: Mutex<Pool> = Mutex::new(Pool::new(MAX_POOLED_BYTES));

fn take(len: usize) -> Option<Vec<f32>> {
    if len < MIN_POOLED_LEN {
        return None;
    }
    // A panic while holding the lock leaves the list consistent (every change is one push or
    // remove), so a poisoned pool is still usable.
    POOL.lock().unwrap_or_else(|e| e.into_inner()).take(len)
}

/// `len` copies of `value`, in recycled storage when there is some.
pub fn filled(len: usize, value: f32) -> Vec<f32> {
    refill(take(len), len, value)
}

fn refill(v: Option<Vec<f32>>, len: usize, value: f32) -> Vec<f32> {
    match v {
        Some(mut v) => {
            v.clear();
            v.resize(len, value);
            v
        }
        None => vec![value; len],
    }
}

/// `len` values of no particular content (earlier tensors' values, or zeros), for outputs that
/// the caller overwrites in full. Skips even the fill of [`filled`]. In debug builds the values
/// are all NaN, recycled or fresh, so a kernel that leaves elements unwritten fails its tests
/// instead of returning stale but plausible numbers.
pub fn overwritten(len: usize) -> Vec<f32> {
    if cfg!(debug_assertions) {
        return filled(len, f32::NAN);
    }
    match take(len) {
        Some(mut v) => {
            if v.len() >= len {
                v.truncate(len);
            } else {
                v.resize(len, 0.0);
            }
            v
        }
        None => vec![0.0; len],
    }
}

/// Sets the most bytes the pool holds (default [`MAX_POOLED_BYTES`]), freeing the oldest
/// buffers beyond it now; 0 turns pooling off.
pub fn set_max_bytes(bytes: usize) {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    pool.max_bytes = bytes;
    pool.trim();
}

/// Hands a buffer back (tensors do this when dropped).
pub fn recycle(v: Vec<f32>) {
    if v.capacity() >= MIN_POOLED_LEN {
        POOL.lock().unwrap_or_else(|e| e.into_inner()).give(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a pool of its own (the global one is shared by tests running in parallel).
    #[test]
    fn buffers_are_reused_best_fit_and_refilled() {
        let mut pool = Pool::new(usize::MAX);
        let (big, bigger) = (MIN_POOLED_LEN + 1000, 3 * MIN_POOLED_LEN);
        let (v, w) = (vec![7.0f32; big], vec![8.0f32; bigger]);
        let (pv, pw) = (v.as_ptr(), w.as_ptr());
        pool.give(w);
        pool.give(v);
        let again = refill(pool.take(MIN_POOLED_LEN), MIN_POOLED_LEN, 2.5);
        assert_eq!(again.as_ptr(), pv, "the smallest buffer that fits");
        assert_eq!(again.len(), MIN_POOLED_LEN);
        assert!(again.iter().all(|&x| x == 2.5), "refilled in full");
        assert!(
            pool.take(MIN_POOLED_LEN).is_none(),
            "the other wastes more than half"
        );
        assert_eq!(pool.take(bigger).map(|v| v.as_ptr()), Some(pw));
        assert_eq!(pool.bytes, 0);
        pool.give(vec![0.0; 100]);
        assert!(
            pool.free.is_empty(),
            "small buffers are left to the allocator"
        );
    }

    #[test]
    #[cfg(debug_assertions)]
    fn debug_builds_hand_out_nan() {
        recycle(vec![1.0; MIN_POOLED_LEN]);
        for len in [10, MIN_POOLED_LEN] {
            assert!(overwritten(len).iter().all(|v| v.is_nan()));
        }
    }

    #[test]
    fn the_oldest_buffers_go_past_the_byte_cap() {
        let len = MIN_POOLED_LEN;
        let mut pool = Pool::new(2 * 4 * len);
        let bufs: Vec<Vec<f32>> = (0..3).map(|_| vec![0.0f32; len]).collect();
        let ptrs: Vec<_> = bufs.iter().map(|v| v.as_ptr()).collect();
        bufs.into_iter().for_each(|v| pool.give(v));
        assert_eq!(pool.bytes, 2 * 4 * len);
        let kept: Vec<_> = pool.free.iter().map(|v| v.as_ptr()).collect();
        assert_eq!(kept, ptrs[1..]);
        pool.max_bytes = 4 * len;
        pool.trim();
        assert_eq!(pool.free.len(), 1);
        assert_eq!(pool.free[0].as_ptr(), ptrs[2]);
    }
}
