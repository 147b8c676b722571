//! Token and cost accounting for paid calls.
//!
//! A [`Usage`] is what one stage run spent; the runner stores it in the action
//! entry, and `status`/`report` add entries up with [`Usage::add`]. Costs come
//! from the per-1k-token prices in the service table, since servers report
//! tokens but not prices.

use serde::{Deserialize, Serialize};

/// What some number of service calls consumed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Usage {
    /// Calls that returned a result.
    pub calls: u64,
    /// Tokens of the prompts, as the server counted them.
    pub prompt_tokens: u64,
    /// Tokens of the completions, as the server counted them.
    pub completion_tokens: u64,
    /// Cost in US dollars, when the service table gives prices.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_usd: Option<f64>,
}

/// Prices per 1000 tokens, from the service table.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pricing {
    /// US dollars per 1000 prompt tokens.
    pub per_1k_prompt: Option<f64>,
    /// US dollars per 1000 completion tokens.
    pub per_1k_completion: Option<f64>,
}

impl Usage {
    /// One call's usage, priced when a price is known.
    pub fn call(prompt_tokens: u64, completion_tokens: u64, pricing: Pricing) -> Self {
        let cost_usd = if pricing.per_1k_prompt.is_none() && pricing.per_1k_completion.is_none() {
            None
        } else {
            let part =
                |price: Option<f64>, tokens: u64| price.unwrap_or(0.0) * tokens as f64 / 1000.0;
            Some(
                part(pricing.per_1k_prompt, prompt_tokens)
                    + part(pricing.per_1k_completion, completion_tokens),
            )
        };
        Self {
            calls: 1,
            prompt_tokens,
            completion_tokens,
            cost_usd,
        }
    }

    /// Prompt plus completion tokens.
    pub fn total_tokens(&self) -> u64 {
        self.prompt_tokens + self.completion_tokens
    }

    /// Adds `other` in place; a cost known on either side is kept.
    pub fn add(&mut self, other: &Usage) {
        self.calls += other.calls;
        self.prompt_tokens += other.prompt_tokens;
        self.completion_tokens += other.completion_tokens;
        self.cost_usd = match (self.cost_usd, other.cost_usd) {
            (None, None) => None,
            (a, b) => Some(a.unwrap_or(0.0) + b.unwrap_or(0.0)),
        };
    }
}

impl std::iter::Sum for Usage {
    fn sum<I: Iterator<Item = Usage>>(iter: I) -> Self {
        iter.fold(Usage::default(), |mut total, u| {
            total.add(&u);
            total
        })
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
        let u = Usage::call(1200, 300, pricing);
        assert_eq!(u.total_tokens(), 1500);
        assert!((u.cost_usd.unwrap() - (3.0 + 3.0)).abs() < 1e-12);
        assert_eq!(Usage::call(5, 5, Pricing::default()).cost_usd, None);
    }

    #[test]
    fn sums_keep_known_costs() {
        let priced = Usage::call(
            1000,
            0,
            Pricing {
                per_1k_prompt: Some(1.0),
                per_1k_completion: None,
            },
        );
        let free = Usage::call(10, 20, Pricing::default());
        let total: Usage = [priced, free, free].into_iter().sum();
        assert_eq!(total.calls, 3);
        assert_eq!(total.prompt_tokens, 1020);
        assert_eq!(total.completion_tokens, 40);
        assert_eq!(total.cost_usd, Some(1.0));
        let json = serde_json::to_string(&free).unwrap();
        assert!(!json.contains("cost"), "{json}");
        assert_eq!(serde_json::from_str::<Usage>(&json).unwrap(), free);
    }
}
