//! A dense, contiguous, row-major f32 tensor: a shape and a shared flat buffer.
//!
//! The buffer sits behind an `Arc`, so `clone` (and with it `Tape::param`, `reshape`,
//! `stop_gradient`, and every value an op saves for its derivative) costs no copy; writing
//! through [`Tensor::data_mut`] copies first if the buffer is shared (copy on write), so a
//! tensor still behaves as a value.

use std::sync::Arc;

use crate::Error;

/// A contiguous row-major f32 array. A scalar has shape `[]` and one element.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Arc<Vec<f32>>,
}

/// Large buffers go back to the [`crate::pool`] for the next tensor of that size when their
/// last tensor drops.
impl Drop for Tensor {
    fn drop(&mut self) {
        if let Some(v) = Arc::get_mut(&mut self.data) {
            crate::pool::recycle(std::mem::take(v));
        }
    }
}

impl Tensor {
    /// Wraps `data` as a tensor of `shape`; the lengths must agree.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Tensor, Error> {
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(Error::Shape {
                op: "Tensor::new",
                detail: format!(
                    "shape {shape:?} holds {numel} elements but {} values were given",
                    data.len()
                ),
            });
        }
        Ok(Tensor::from_parts(shape.to_vec(), data))
    }

    /// Internal constructor for buffers whose length is correct by construction.
    pub(crate) fn from_parts(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor {
            shape,
            data: Arc::new(data),
        }
    }

    /// The same buffer (shared, not copied) under `shape`, whose element count the caller has
    /// checked.
    pub(crate) fn view_as(&self, shape: &[usize]) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), self.numel());
        Tensor {
            shape: shape.to_vec(),
            data: Arc::clone(&self.data),
        }
    }

    pub fn zeros(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 0.0)
    }

    /// Values drawn uniformly from [lo, hi) by `rng` (initialisation, tests, benches).
    pub fn uniform(shape: &[usize], lo: f32, hi: f32, rng: &mut crate::rng::SplitMix64) -> Tensor {
        Tensor::from_parts(
            shape.to_vec(),
            rng.uniform_vec(shape.iter().product(), lo, hi),
        )
    }

    pub fn full(shape: &[usize], v: f32) -> Tensor {
        Tensor::from_parts(
            shape.to_vec(),
            crate::pool::filled(shape.iter().product(), v),
        )
    }

    pub fn scalar(v: f32) -> Tensor {
        Tensor::from_parts(Vec::new(), vec![v])
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// The buffer for writing; copied first (into pooled storage) if another tensor shares it.
    pub fn data_mut(&mut self) -> &mut [f32] {
        if Arc::get_mut(&mut self.data).is_none() {
            let mut copy = crate::pool::overwritten(self.data.len());
            copy.copy_from_slice(&self.data);
            self.data = Arc::new(copy);
        }
        Arc::get_mut(&mut self.data).expect("unshared after the copy")
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The buffer, moved out if this tensor is its only owner, else copied.
    pub fn into_data(mut self) -> Vec<f32> {
        match Arc::get_mut(&mut self.data) {
            Some(v) => std::mem::take(v),
            None => self.data.to_vec(),
        }
    }

    /// Whether `self` and `other` share one buffer (views, parameters on a tape).
    pub fn shares_data(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.data, &other.data)
    }

    /// The same buffer (shared) under another shape with the same number of elements.
    pub fn reshaped(self, shape: &[usize]) -> Result<Tensor, Error> {
        let numel: usize = shape.iter().product();
        if numel != self.numel() {
            return Err(Error::Shape {
                op: "Tensor::reshaped",
                detail: format!("{:?} -> {shape:?}", self.shape),
            });
        }
        Ok(self.view_as(shape))
    }

    /// `self += other` element-wise; shapes must be equal.
    pub fn add_assign(&mut self, other: &Tensor) -> Result<(), Error> {
        if self.shape != other.shape {
            return Err(Error::Shape {
                op: "Tensor::add_assign",
                detail: format!("{:?} += {:?}", self.shape, other.shape),
            });
        }
        crate::ops::elementwise::add_into(self.data_mut(), other.data());
        Ok(())
    }
}
