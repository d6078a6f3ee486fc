//! A dense, contiguous, row-major f32 tensor: a shape and a flat buffer, nothing else.

use crate::Error;

/// A contiguous row-major f32 array. A scalar has shape `[]` and one element.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

/// Large buffers go back to the [`crate::pool`] for the next tensor of that size.
impl Drop for Tensor {
    fn drop(&mut self) {
        crate::pool::recycle(std::mem::take(&mut self.data));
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
        Ok(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// Internal constructor for buffers whose length is correct by construction.
    pub(crate) fn from_parts(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor { shape, data }
    }

    pub fn zeros(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 0.0)
    }

    /// Values drawn uniformly from [lo, hi) by `rng` (initialisation, tests, benches).
    pub fn uniform(shape: &[usize], lo: f32, hi: f32, rng: &mut crate::rng::SplitMix64) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: rng.uniform_vec(shape.iter().product(), lo, hi),
        }
    }

    pub fn full(shape: &[usize], v: f32) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: crate::pool::filled(shape.iter().product(), v),
        }
    }

    pub fn scalar(v: f32) -> Tensor {
        Tensor {
            shape: Vec::new(),
            data: vec![v],
        }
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

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    pub fn into_data(mut self) -> Vec<f32> {
        std::mem::take(&mut self.data)
    }

    /// The same buffer under another shape with the same number of elements.
    pub fn reshaped(self, shape: &[usize]) -> Result<Tensor, Error> {
        Tensor::new(shape, self.into_data())
    }

    /// `self += other` element-wise; shapes must be equal.
    pub fn add_assign(&mut self, other: &Tensor) -> Result<(), Error> {
        if self.shape != other.shape {
            return Err(Error::Shape {
                op: "Tensor::add_assign",
                detail: format!("{:?} += {:?}", self.shape, other.shape),
            });
        }
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
        Ok(())
    }
}
