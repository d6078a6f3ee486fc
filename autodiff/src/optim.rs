//! Adam (classic L2 weight decay, as `torch.optim.Adam`) and a step learning-rate schedule
//! (as `torch.optim.lr_scheduler.StepLR`), docs/method/10-training.md §10.

use crate::ParamStore;

/// Adam with L2 weight decay added to the gradient (not decoupled AdamW), no AMSGrad.
/// The moment buffers are created on the first step, one per parameter of the store.
#[derive(Clone, Debug)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    step_count: u64,
    first_moment: Vec<Vec<f32>>,
    second_moment: Vec<Vec<f32>>,
}

impl Adam {
    /// PyTorch's defaults for betas (0.9, 0.999) and eps (1e-8).
    pub fn new(lr: f32, weight_decay: f32) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            step_count: 0,
            first_moment: Vec::new(),
            second_moment: Vec::new(),
        }
    }

    /// Number of steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step_count
    }

    /// The moment buffers, one pair per parameter in store order (empty before the first step),
    /// for checkpoints.
    pub fn moments(&self) -> impl Iterator<Item = (&[f32], &[f32])> {
        self.first_moment
            .iter()
            .zip(&self.second_moment)
            .map(|(m, v)| (m.as_slice(), v.as_slice()))
    }

    /// Restores a checkpointed state: the step count and each parameter's (first, second)
    /// moments, in store order; the caller checks the lengths against the store.
    pub fn restore(&mut self, steps: u64, moments: Vec<(Vec<f32>, Vec<f32>)>) {
        self.step_count = steps;
        (self.first_moment, self.second_moment) = moments.into_iter().unzip();
    }

    /// One update of every parameter from its accumulated gradient. Parameters added to the
    /// store after the first step get fresh moments.
    ///
    /// The arithmetic follows PyTorch's single-tensor Adam in order, so results agree to f32
    /// rounding: `g += wd·p; m = β1·m + (1−β1)·g; v = β2·v + (1−β2)·g²;
    /// p -= (lr / (1−β1ᵗ)) · m / (√v / √(1−β2ᵗ) + eps)`.
    pub fn step(&mut self, store: &mut ParamStore) {
        self.step_count += 1;
        let t = self.step_count as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = self.lr / bias1;
        while self.first_moment.len() < store.len() {
            let n = store.value(crate::ParamId(self.first_moment.len())).numel();
            self.first_moment.push(vec![0.0; n]);
            self.second_moment.push(vec![0.0; n]);
        }
        let (b1, b2, eps, wd) = (self.beta1, self.beta2, self.eps, self.weight_decay);
        for ((value, grad), (m, v)) in store.values_and_grads_mut().zip(
            self.first_moment
                .iter_mut()
                .zip(self.second_moment.iter_mut()),
        ) {
            for (((p, &g), m), v) in value.data_mut().iter_mut().zip(grad.data()).zip(m).zip(v) {
                let g = if wd != 0.0 { g + wd * *p } else { g };
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                let denom = v.sqrt() / bias2_sqrt + eps;
                *p -= step_size * *m / denom;
            }
        }
    }
}

/// Learning rate `base_lr · gamma^floor(epoch / step_size)` for a 0-based epoch counter
/// (PyTorch's StepLR after `epoch` scheduler steps). docs/method/10-training.md §10 uses step_size
/// 1, gamma 0.95.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLr {
    pub base_lr: f32,
    pub step_size: usize,
    pub gamma: f32,
}

impl StepLr {
    /// `step_size` 0 is treated as 1.
    pub fn new(base_lr: f32, step_size: usize, gamma: f32) -> Self {
        StepLr {
            base_lr,
            step_size: step_size.max(1),
            gamma,
        }
    }

    pub fn lr_at(&self, epoch: usize) -> f32 {
        self.base_lr * self.gamma.powi((epoch / self.step_size) as i32)
    }

    /// Sets the optimiser's learning rate for (0-based) `epoch`.
    pub fn apply(&self, adam: &mut Adam, epoch: usize) {
        adam.lr = self.lr_at(epoch);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Tensor;

    #[test]
    fn adam_two_steps_by_hand() {
        let mut store = ParamStore::new();
        let id = store.add("w", Tensor::new(&[2], vec![1.0, -2.0]).unwrap());
        let mut adam = Adam::new(0.1, 0.01);
        let mut expected = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        let grads = [[0.5f64, -0.25], [0.3, 0.1]];
        for (t, g) in grads.iter().enumerate() {
            store
                .grad_mut(id)
                .data_mut()
                .copy_from_slice(&[g[0] as f32, g[1] as f32]);
            adam.step(&mut store);
            // Textbook Adam with L2 term, in f64.
            let t = (t + 1) as i32;
            for i in 0..2 {
                let gi = g[i] + 0.01 * expected[i];
                m[i] = 0.9 * m[i] + 0.1 * gi;
                v[i] = 0.999 * v[i] + 0.001 * gi * gi;
                let mhat = m[i] / (1.0 - 0.9f64.powi(t));
                let vhat = v[i] / (1.0 - 0.999f64.powi(t));
                expected[i] -= 0.1 * mhat / (vhat.sqrt() + 1e-8);
            }
            for (&got, &want) in store.value(id).data().iter().zip(&expected) {
                assert!(
                    (got as f64 - want).abs() < 1e-6,
                    "step {t}: {got} vs {want}"
                );
            }
        }
        // First step of Adam moves every coordinate by ~lr against the gradient's sign.
        assert!((store.value(id).data()[0] - (1.0 - 0.2)).abs() < 0.05);
    }

    #[test]
    fn step_lr_schedule() {
        let s = StepLr::new(1e-4, 1, 0.95);
        assert_eq!(s.lr_at(0), 1e-4);
        assert!((s.lr_at(19) - 1e-4 * 0.95f32.powi(19)).abs() < 1e-12);
        assert!((s.lr_at(19) - 3.77e-5).abs() < 1e-7); // docs/method/10-training.md §10: epoch 20 ≈ 3.77e-5
        let s2 = StepLr::new(1.0, 3, 0.5);
        assert_eq!([s2.lr_at(2), s2.lr_at(3), s2.lr_at(6)], [1.0, 0.5, 0.25]);
        let mut adam = Adam::new(1.0, 0.0);
        s2.apply(&mut adam, 4);
        assert_eq!(adam.lr, 0.5);
    }
}
