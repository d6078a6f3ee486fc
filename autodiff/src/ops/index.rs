use crate::{Error, Tensor};
pub(crate) fn gather_rows(_x: &Tensor, _idx: &[usize], _s: bool, _op: &'static str) -> Result<Tensor, Error> { todo!() }
pub(crate) fn gather_max(_x: &Tensor, _t: &[usize], _k: usize) -> Result<(Tensor, Vec<usize>), Error> { todo!() }
