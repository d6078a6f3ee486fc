use crate::{Error, Grads, ParamStore, Tape, Tensor, Var};
pub(crate) fn run(_tape: &mut Tape, _out: Var, _up: Tensor, _s: &mut ParamStore) -> Result<Grads, Error> { todo!() }
