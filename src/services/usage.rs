//! Token and cost accounting for paid calls.
//!
//! Servers report tokens but not prices, so the cost of a call comes from the
//! per-1k-token prices of its service table. The result is the runner's
//! [`Usage`] (stored in the action entry, totalled by `status` and `report`).

pub use crate::stage::Usage;

/// Prices per 1000 tokens, from the service table.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pricing {
    /// US dollars per 1000 prompt tokens.
    pub per_1k_prompt: Option<f64>,
    /// US dollars per 1000 completion tokens.
    pub per_1k_completion: Option<f64>,
}

impl Pricing {
    /// One call's usage; an unpriced kind of token costs nothing.
    pub fn call(&self, prompt_tokens: u64, completion_tokens: u64) -> Usage {
        let part = |price: Option<f64>, tokens: u64| price.unwrap_or(0.0) * tokens as f64 / 1000.0;
        Usage {
            calls: 1,
            prompt_tokens,
            completion_tokens,
            cost_usd: part(self.per_1k_prompt, prompt_tokens)
                + part(self.per_1k_completion, completion_tokens),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prices_are_per_thousand_tokens() {
        let pricing = Pricing {
            per_1k_prompt: Some(2.5),
            per_1k_completion: Some(10.0),
        };
        let u = pricing.call(1200, 300);
        assert_eq!(
            (u.calls, u.prompt_tokens, u.completion_tokens),
            (1, 1200, 300)
        );
        assert!((u.cost_usd - (3.0 + 3.0)).abs() < 1e-12);
        assert_eq!(Pricing::default().call(5, 5).cost_usd, 0.0);
    }

    #[test]
    fn calls_add_up() {
        let priced = Pricing {
            per_1k_prompt: Some(1.0),
            per_1k_completion: None,
        };
        let mut total = Usage::default();
        for u in [
            priced.call(1000, 0),
            Pricing::default().call(10, 20),
            Pricing::default().call(10, 20),
        ] {
            total.add(&u);
        }
        assert_eq!(
            (total.calls, total.prompt_tokens, total.completion_tokens),
            (3, 1020, 40)
        );
        assert!((total.cost_usd - 1.0).abs() < 1e-12);
    }
}
