//! Forward kernels grouped by family, each with the derivative helpers `backward.rs` calls and
//! unit tests against naive references. Kernels work on plain [`Tensor`]s; the tape methods in
//! `tape.rs` wrap them.
//!
//! Parallelism convention (outside GEMM and conv): a kernel goes parallel above
//! [`PAR_ELEMENTS`] and cuts its work into pieces whose size follows from the shapes alone
//! (`elementwise::CHUNK` elements, or whole rows / outer blocks of about that size); any sum
//! over several pieces adds per-piece partials in piece order. So no result depends on the
//! thread count or on rayon's scheduling.
//!
//! [`Tensor`]: crate::Tensor

pub(crate) mod attention;
pub mod conv;
pub(crate) mod elementwise;
pub(crate) mod index;
pub mod matmul;
pub(crate) mod norm;
pub(crate) mod reduce;
pub(crate) mod resize;
pub(crate) mod shape;
mod winograd;

/// Element counts above which element-wise loops are split across rayon threads; below it the
/// fork/join overhead (a few µs) exceeds the work.
pub(crate) const PAR_ELEMENTS: usize = 1 << 16;

/// Row-major strides of `shape`.
pub(crate) fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Memory offsets, in row-major order of the positions of `shape`, of a tensor addressed with
/// `strides` (stride 0 = broadcast axis). Used by broadcasting, reductions and permutes.
pub(crate) struct Offsets {
    shape: Vec<usize>,
    strides: Vec<usize>,
    index: Vec<usize>,
    offset: usize,
    remaining: usize,
}

impl Offsets {
    pub(crate) fn new(shape: &[usize], strides: &[usize]) -> Offsets {
        Offsets::starting_at(shape, strides, 0)
    }

    /// The walk from position `start` (row-major over `shape`) on, so that parallel tasks can
    /// each walk their own piece.
    pub(crate) fn starting_at(shape: &[usize], strides: &[usize], start: usize) -> Offsets {
        let total: usize = shape.iter().product();
        let mut index = vec![0; shape.len()];
        let (mut rest, mut offset) = (start, 0);
        for d in (0..shape.len()).rev() {
            index[d] = rest % shape[d].max(1);
            rest /= shape[d].max(1);
            offset += index[d] * strides[d];
        }
        Offsets {
            shape: shape.to_vec(),
            strides: strides.to_vec(),
            index,
            offset,
            remaining: total.saturating_sub(start),
        }
    }
}

impl Iterator for Offsets {
    type Item = usize;
    fn next(&mut self) -> Option<usize> {
        if self.remaining == 0 {
            return None;
        }
        self.remaining -= 1;
        let current = self.offset;
        for d in (0..self.shape.len()).rev() {
            self.index[d] += 1;
            self.offset += self.strides[d];
            if self.index[d] < self.shape[d] {
                break;
            }
            self.offset -= self.strides[d] * self.shape[d];
            self.index[d] = 0;
        }
        Some(current)
    }
}

/// Splits `shape` around `axis` into (outer, axis length, inner) element counts.
pub(crate) fn split_axis(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    let outer = shape[..axis].iter().product();
    let inner = shape[axis + 1..].iter().product();
    (outer, shape[axis], inner)
}

pub(crate) fn check_axis(op: &'static str, axis: usize, ndim: usize) -> Result<(), crate::Error> {
    if axis >= ndim {
        return Err(crate::Error::Axis { op, axis, ndim });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_walk_broadcast_and_permute() {
        // A [2, 3] tensor read transposed as [3, 2]: strides (1, 3).
        let o: Vec<usize> = Offsets::new(&[3, 2], &[1, 3]).collect();
        assert_eq!(o, vec![0, 3, 1, 4, 2, 5]);
        // Broadcasting a [3] row over [2, 3].
        let o: Vec<usize> = Offsets::new(&[2, 3], &[0, 1]).collect();
        assert_eq!(o, vec![0, 1, 2, 0, 1, 2]);
        assert_eq!(strides(&[2, 3, 4]), vec![12, 4, 1]);
        assert_eq!(Offsets::new(&[], &[]).collect::<Vec<_>>(), vec![0]);
        let o: Vec<usize> = Offsets::starting_at(&[3, 2], &[1, 3], 3).collect();
        assert_eq!(o, vec![4, 2, 5]);
    }
}
