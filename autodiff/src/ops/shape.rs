use crate::{Error, Tensor};
pub(crate) fn concat(_xs: &[&Tensor], _axis: usize) -> Result<Tensor, Error> { todo!() }
pub(crate) fn slice(_x: &Tensor, _axis: usize, _s: usize, _e: usize) -> Result<Tensor, Error> { todo!() }
pub(crate) fn permute(_x: &Tensor, _p: &[usize]) -> Result<Tensor, Error> { todo!() }
