//! Persistent, named parameters and their accumulated gradients, outliving any one tape.

use crate::{Error, Tensor};

/// Handle to one parameter of a [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// Position in the store (insertion order).
    pub fn index(self) -> usize {
        self.0
    }
}

/// Parameters in insertion order, each with a name, a value and a gradient buffer of the same
/// shape. `Tape::backward` adds into the gradients (so several backward passes sum, as PyTorch
/// does with gradient accumulation); `zero_grad` clears them.
#[derive(Clone, Debug, Default)]
pub struct ParamStore {
    names: Vec<String>,
    values: Vec<Tensor>,
    grads: Vec<Tensor>,
}

impl ParamStore {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a parameter. Names are for checkpoints and messages; uniqueness is the caller's job
    /// (checked by [`ParamStore::find`] users).
    pub fn add(&mut self, name: &str, t: Tensor) -> ParamId {
        self.names.push(name.to_string());
        self.grads.push(Tensor::zeros(t.shape()));
        self.values.push(t);
        ParamId(self.values.len() - 1)
    }

    pub fn value(&self, id: ParamId) -> &Tensor {
        &self.values[id.0]
    }

    pub fn value_mut(&mut self, id: ParamId) -> &mut Tensor {
        &mut self.values[id.0]
    }

    /// Replaces a value (e.g. loading a checkpoint); the shape must not change.
    pub fn set(&mut self, id: ParamId, t: Tensor) -> Result<(), Error> {
        if t.shape() != self.values[id.0].shape() {
            return Err(Error::Shape {
                op: "ParamStore::set",
                detail: format!(
                    "parameter '{}' has shape {:?}, new value {:?}",
                    self.names[id.0],
                    self.values[id.0].shape(),
                    t.shape()
                ),
            });
        }
        self.values[id.0] = t;
        Ok(())
    }

    pub fn grad(&self, id: ParamId) -> &Tensor {
        &self.grads[id.0]
    }

    pub fn grad_mut(&mut self, id: ParamId) -> &mut Tensor {
        &mut self.grads[id.0]
    }

    pub fn name(&self, id: ParamId) -> &str {
        &self.names[id.0]
    }

    pub fn find(&self, name: &str) -> Option<ParamId> {
        self.names.iter().position(|n| n == name).map(ParamId)
    }

    pub fn zero_grad(&mut self) {
        for g in &mut self.grads {
            g.data_mut().fill(0.0);
        }
    }

    /// `(id, name, value)` in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &str, &Tensor)> {
        self.names
            .iter()
            .zip(&self.values)
            .enumerate()
            .map(|(i, (n, v))| (ParamId(i), n.as_str(), v))
    }

    pub fn ids(&self) -> impl Iterator<Item = ParamId> {
        (0..self.values.len()).map(ParamId)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.names.iter().map(String::as_str)
    }

    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Total number of scalars over all parameters.
    pub fn num_scalars(&self) -> usize {
        self.values.iter().map(Tensor::numel).sum()
    }

    /// Values and gradients at once, for optimisers.
    pub(crate) fn values_and_grads_mut(&mut self) -> impl Iterator<Item = (&mut Tensor, &Tensor)> {
        self.values.iter_mut().zip(&self.grads)
    }
}
