//! Finite-difference gradient checks.
use crate::{Error, Tape, Tensor, Var};

/// Step and tolerances of a finite-difference check.
#[derive(Clone, Copy, Debug)]
pub struct GradCheck {
    /// Central-difference step.
    pub eps: f32,
    /// Allowed |analytic − numeric| ≤ atol + rtol·|numeric|.
    pub atol: f64,
    pub rtol: f64,
    /// Seed of the random upstream gradient.
    pub seed: u64,
}

/// Outcome of a check: the worst element found.
#[derive(Clone, Debug)]
pub struct GradCheckReport {
    pub max_abs_err: f64,
    pub worst: Option<(usize, usize, f64, f64)>,
    pub failures: Vec<String>,
}

impl GradCheck {
    pub fn run<F>(&self, _inputs: &[Tensor], _f: F) -> Result<GradCheckReport, Error>
    where
        F: Fn(&mut Tape, &[Var]) -> Result<Var, Error>,
    {
        todo!()
    }
}
