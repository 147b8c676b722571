//! The fallback when the agent gives no usable answer: the paper's ablation
//! baseline (section 4.4, "Material agent for material classification"), which
//! matches every library material with equal weights (alpha = 1) and lets the
//! lowest-loss materials vote for their category.

/// How many of the lowest-loss materials vote (section 4.4: 10).
pub const FALLBACK_VOTERS: usize = 10;

/// Categories ranked by votes among the `voters` lowest-loss `(material,
/// category, loss)` triples; a tie goes to the category whose best material has
/// the lower loss. NaN losses never vote.
pub fn vote_categories<M: AsRef<str>, C: AsRef<str>>(
    candidates: &[(M, C, f64)],
    voters: usize,
) -> Vec<String> {
    let mut ranked: Vec<&(M, C, f64)> = candidates.iter().filter(|c| !c.2.is_nan()).collect();
    ranked.sort_by(|a, b| a.2.total_cmp(&b.2));
    // (category, votes, best loss), in order of first appearance = increasing best loss.
    let mut tally: Vec<(String, usize, f64)> = Vec::new();
    for (_, category, loss) in ranked.into_iter().take(voters) {
        match tally.iter_mut().find(|t| t.0 == category.as_ref()) {
            Some(t) => t.1 += 1,
            None => tally.push((category.as_ref().to_string(), 1, *loss)),
        }
    }
    // Stable sort: equal votes keep the order of their best loss.
    tally.sort_by_key(|t| std::cmp::Reverse(t.1));
    tally.into_iter().map(|t| t.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn majority_of_the_lowest_losses_wins() {
        let c = [
            ("oak", "wood", 1.0),
            ("steel", "metal", 0.5),
            ("pine", "wood", 1.1),
            ("walnut", "wood", 1.2),
            ("iron", "metal", 5.0),
            ("granite", "stone", f64::NAN),
        ];
        assert_eq!(vote_categories(&c, 10), ["wood", "metal"]);
        // With three voters: steel, oak, pine -> wood 2, metal 1.
        assert_eq!(vote_categories(&c, 3), ["wood", "metal"]);
        // With two voters the tie goes to the lower loss.
        assert_eq!(vote_categories(&c, 2), ["metal", "wood"]);
        assert!(vote_categories::<&str, &str>(&[], 10).is_empty());
    }
}
