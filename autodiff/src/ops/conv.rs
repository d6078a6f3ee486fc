use crate::{Conv2d, Error, Tensor};
pub fn conv2d(_x: &Tensor, _w: &Tensor, _b: Option<&Tensor>, _cfg: Conv2d) -> Result<Tensor, Error> { todo!() }
