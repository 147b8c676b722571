//! Adam (Kingma and Ba, 2015) over a flat parameter vector, with an optional
//! box constraint applied after every step (projected Adam), which is how
//! normalised material parameters stay in `[0, 1]`.

use serde::{Deserialize, Serialize};

/// Adam's constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub epsilon: f32,
}

/// The paper's defaults (Kingma and Ba): 0.9, 0.999, 1e-8.
impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        }
    }
}

/// The optimiser state of one parameter vector.
#[derive(Debug, Clone)]
pub struct Adam {
    config: AdamConfig,
    m: Vec<f32>,
    v: Vec<f32>,
    steps: i32,
}

impl Adam {
    pub fn new(len: usize, config: AdamConfig) -> Adam {
        Adam {
            config,
            m: vec![0.0; len],
            v: vec![0.0; len],
            steps: 0,
        }
    }

    /// Forgets the moments of element `k` (after it was set from outside).
    pub fn reset(&mut self, k: usize) {
        self.m[k] = 0.0;
        self.v[k] = 0.0;
    }

    /// One step of size `lr` along `-grad`, then clamps into `bounds`.
    pub fn step(&mut self, x: &mut [f32], grad: &[f32], lr: f32, bounds: Option<(f32, f32)>) {
        self.step_scaled(x, grad, lr, None, bounds);
    }

    /// [`Adam::step`] with element `k`'s step size `lr * scales[k]` (the
    /// moments are kept alike, so a scale only slows an element down).
    pub fn step_scaled(
        &mut self,
        x: &mut [f32],
        grad: &[f32],
        lr: f32,
        scales: Option<&[f32]>,
        bounds: Option<(f32, f32)>,
    ) {
        debug_assert_eq!(x.len(), self.m.len());
        self.steps += 1;
        let AdamConfig {
            beta1,
            beta2,
            epsilon,
        } = self.config;
        let c1 = 1.0 - beta1.powi(self.steps);
        let c2 = 1.0 - beta2.powi(self.steps);
        for k in 0..x.len() {
            let g = if grad[k].is_finite() { grad[k] } else { 0.0 };
            self.m[k] = beta1 * self.m[k] + (1.0 - beta1) * g;
            self.v[k] = beta2 * self.v[k] + (1.0 - beta2) * g * g;
            let lr = scales.map_or(lr, |s| lr * s[k]);
            let step = lr * (self.m[k] / c1) / ((self.v[k] / c2).sqrt() + epsilon);
            x[k] -= step;
            if let Some((lo, hi)) = bounds {
                x[k] = x[k].clamp(lo, hi);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_the_learning_rate_and_minimises_a_quadratic() {
        let mut adam = Adam::new(2, AdamConfig::default());
        let mut x = [0.5f32, 0.5];
        adam.step(&mut x, &[3.0, -0.01], 0.1, None);
        // Bias correction makes the first step lr * sign(g).
        assert!(
            (x[0] - 0.4).abs() < 1e-6 && (x[1] - 0.6).abs() < 1e-4,
            "{x:?}"
        );
        // f = (x0 - 0.2)^2 + 10 (x1 - 2)^2 with x1 bounded by 1: x -> (0.2, 1).
        for _ in 0..500 {
            let g = [2.0 * (x[0] - 0.2), 20.0 * (x[1] - 2.0)];
            adam.step(&mut x, &g, 0.02, Some((0.0, 1.0)));
        }
        assert!((x[0] - 0.2).abs() < 1e-2 && x[1] == 1.0, "{x:?}");
    }
}
