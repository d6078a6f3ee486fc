use crate::{Error, Tensor};
pub(crate) fn resize_bilinear(_x: &Tensor, _h: usize, _w: usize) -> Result<Tensor, Error> { todo!() }
