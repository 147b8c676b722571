//! Learning-rate schedules: the step size of iteration `i` of `n` is the base
//! rate times a factor that decays from 1 to `final_fraction`.

use serde::{Deserialize, Serialize};

/// How the factor goes from 1 to `final_fraction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Decay {
    /// No decay.
    Constant,
    /// Straight line.
    Linear,
    /// Half a cosine: slow at both ends.
    #[default]
    Cosine,
}

/// A learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Schedule {
    pub decay: Decay,
    /// The factor at the last iteration.
    pub final_fraction: f32,
}

/// Cosine decay to a tenth: large steps find the basin, small ones settle.
impl Default for Schedule {
    fn default() -> Self {
        Schedule {
            decay: Decay::Cosine,
            final_fraction: 0.1,
        }
    }
}

impl Schedule {
    /// The factor of iteration `i` (from 0) of `n`.
    pub fn factor(&self, i: usize, n: usize) -> f32 {
        let s = if n <= 1 {
            0.0
        } else {
            (i.min(n - 1) as f32) / (n - 1) as f32
        };
        let f = self.final_fraction;
        match self.decay {
            Decay::Constant => 1.0,
            Decay::Linear => 1.0 + (f - 1.0) * s,
            Decay::Cosine => f + (1.0 - f) * 0.5 * (1.0 + (std::f32::consts::PI * s).cos()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn factors_run_from_one_to_the_final_fraction() {
        for decay in [Decay::Linear, Decay::Cosine] {
            let s = Schedule {
                decay,
                final_fraction: 0.2,
            };
            assert!((s.factor(0, 11) - 1.0).abs() < 1e-6);
            assert!((s.factor(10, 11) - 0.2).abs() < 1e-6);
            assert!((s.factor(5, 11) - 0.6).abs() < 1e-6, "{decay:?}");
            assert!(s.factor(3, 11) > s.factor(4, 11));
        }
        let c = Schedule {
            decay: Decay::Constant,
            ..Default::default()
        };
        assert_eq!(c.factor(7, 11), 1.0);
    }
}
