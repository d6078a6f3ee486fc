//! Finite-difference gradient checks, reusable by any crate built on the engine.
//!
//! For a function f of some input tensors, the check contracts the output with a seeded random
//! upstream gradient u, L(x) = Σ u ⊙ f(x) (accumulated in f64), and compares the engine's
//! gradient of L against central differences (L(x + h·e_i) − L(x − h·e_i)) / 2h for every input
//! element i.

use crate::rng::SplitMix64;
use crate::{Error, ParamStore, Tape, Tensor, Var};

/// Step and tolerances of a finite-difference check.
#[derive(Clone, Copy, Debug)]
pub struct GradCheck {
    /// Central-difference step h.
    pub eps: f32,
    /// An element passes when |analytic − numeric| ≤ atol + rtol·|numeric|.
    pub atol: f64,
    pub rtol: f64,
    /// Seed of the random upstream gradient.
    pub seed: u64,
}

impl Default for GradCheck {
    /// h = 1e-2 with atol 2e-3, rtol 1e-2. The forward runs in f32, so L carries rounding noise
    /// of ~1e-7·Σ|u·y|, amplified by 1/2h in the difference quotient; a smaller h trades
    /// truncation error (O(h²), ~1e-5 here) for more noise. These tolerances are what f32 finite
    /// differences can resolve; exact agreement is tested against naive kernels and PyTorch.
    fn default() -> Self {
        GradCheck {
            eps: 1e-2,
            atol: 2e-3,
            rtol: 1e-2,
            seed: 0x5eed,
        }
    }
}

/// One element whose gradients disagree.
#[derive(Clone, Debug)]
pub struct Mismatch {
    pub input: usize,
    pub element: usize,
    pub analytic: f64,
    pub numeric: f64,
}

/// Outcome of a check.
#[derive(Clone, Debug)]
pub struct GradCheckReport {
    /// Number of input elements compared.
    pub checked: usize,
    pub max_abs_err: f64,
    /// Largest |numeric| seen (the scale the errors compare against).
    pub max_abs_grad: f64,
    pub mismatches: Vec<Mismatch>,
}

impl GradCheckReport {
    pub fn ok(&self) -> bool {
        self.mismatches.is_empty()
    }

    /// Panics with the first mismatches if the check failed (for tests).
    pub fn assert_ok(&self, what: &str) {
        if !self.ok() {
            let first: Vec<String> = self
                .mismatches
                .iter()
                .take(8)
                .map(|m| {
                    format!(
                        "input {} [{}]: analytic {:.6e}, numeric {:.6e}",
                        m.input, m.element, m.analytic, m.numeric
                    )
                })
                .collect();
            panic!(
                "gradient check '{what}' failed at {} of {} elements (max |err| {:.3e}, max |grad| {:.3e}):\n  {}",
                self.mismatches.len(),
                self.checked,
                self.max_abs_err,
                self.max_abs_grad,
                first.join("\n  ")
            );
        }
    }
}

impl GradCheck {
    /// Checks the gradient of `f` with respect to every element of every input. `f` builds its
    /// output on the given tape from the input variables (one per tensor, in order); it is called
    /// once on a training tape and twice per element on inference tapes.
    pub fn run<F>(&self, inputs: &[Tensor], f: F) -> Result<GradCheckReport, Error>
    where
        F: Fn(&mut Tape, &[Var]) -> Result<Var, Error>,
    {
        let mut tape = Tape::new();
        let vars: Vec<Var> = inputs.iter().map(|t| tape.input(t.clone())).collect();
        let out = f(&mut tape, &vars)?;
        let shape = tape.get(out, "gradcheck")?.shape().to_vec();
        let mut rng = SplitMix64::new(self.seed);
        let numel = shape.iter().product();
        let upstream = Tensor::new(&shape, rng.uniform_vec(numel, -1.0, 1.0))?;
        let mut store = ParamStore::new();
        let grads = tape.backward_with(out, upstream.clone(), &mut store)?;

        let contract = |xs: &[Tensor]| -> Result<f64, Error> {
            let mut t = Tape::inference();
            let vs: Vec<Var> = xs.iter().map(|x| t.constant(x.clone())).collect();
            let y = f(&mut t, &vs)?;
            Ok(t.get(y, "gradcheck")?
                .data()
                .iter()
                .zip(upstream.data())
                .map(|(&y, &u)| y as f64 * u as f64)
                .sum())
        };
        let mut report = GradCheckReport {
            checked: 0,
            max_abs_err: 0.0,
            max_abs_grad: 0.0,
            mismatches: Vec::new(),
        };
        let mut probe = inputs.to_vec();
        for (k, x) in inputs.iter().enumerate() {
            let zeros = Tensor::zeros(x.shape());
            let analytic = grads.wrt(vars[k]).unwrap_or(&zeros);
            for e in 0..x.numel() {
                let orig = x.data()[e];
                probe[k].data_mut()[e] = orig + self.eps;
                let plus = contract(&probe)?;
                probe[k].data_mut()[e] = orig - self.eps;
                let minus = contract(&probe)?;
                probe[k].data_mut()[e] = orig;
                // The actual step in f32 (orig ± eps rounds), so the quotient uses it.
                let h = ((orig + self.eps) as f64 - (orig - self.eps) as f64) / 2.0;
                let numeric = (plus - minus) / (2.0 * h);
                let a = analytic.data()[e] as f64;
                let err = (a - numeric).abs();
                report.checked += 1;
                report.max_abs_err = report.max_abs_err.max(err);
                report.max_abs_grad = report.max_abs_grad.max(numeric.abs());
                // Written so that a NaN on either side counts as a mismatch.
                let within = err <= self.atol + self.rtol * numeric.abs();
                if !within {
                    report.mismatches.push(Mismatch {
                        input: k,
                        element: e,
                        analytic: a,
                        numeric,
                    });
                }
            }
        }
        Ok(report)
    }
}
