use crate::tape::GroupLayout;
use crate::{Error, Tensor};
type Normed = (Tensor, Vec<f32>, Vec<f32>);
pub(crate) fn layer_norm(_x: &Tensor, _w: &Tensor, _b: &Tensor, _eps: f32) -> Result<Normed, Error> { todo!() }
pub(crate) fn group_norm(_x: &Tensor, _g: usize, _w: &Tensor, _b: &Tensor, _eps: f32, _l: GroupLayout, _op: &'static str) -> Result<Normed, Error> { todo!() }
