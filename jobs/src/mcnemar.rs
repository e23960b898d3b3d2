//! McNemar's exact test of two methods on the same episodes: only the discordant pairs (one
//! succeeded, the other not) carry information, and under "no difference" each falls either
//! way with probability 1/2.

use serde::Serialize;

/// Two methods compared on paired episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct McNemar {
    pub method: String,
    pub reference: String,
    pub pairs: u32,
    /// `method` succeeded where `reference` failed, and the other way round.
    pub only_method: u32,
    pub only_reference: u32,
    /// Two-sided exact p-value (binomial on the discordant pairs).
    pub p_value: f64,
}

/// The two-sided exact p-value of `b` against `c` discordant pairs.
pub fn exact_p_value(b: u32, c: u32) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X <= k) for X ~ Binomial(n, 1/2), in log space (n can be hundreds).
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_choose = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// Compares `method` with `reference` over the episodes both ran (matched by key).
pub fn mcnemar<K: Ord + Clone>(
    method: &str,
    reference: &str,
    method_outcomes: &[(K, bool)],
    reference_outcomes: &[(K, bool)],
) -> McNemar {
    let reference_by_key: std::collections::BTreeMap<K, bool> =
        reference_outcomes.iter().cloned().collect();
    let (mut pairs, mut b, mut c) = (0, 0, 0);
    for (k, m) in method_outcomes {
        if let Some(r) = reference_by_key.get(k) {
            pairs += 1;
            match (m, r) {
                (true, false) => b += 1,
                (false, true) => c += 1,
                _ => {}
            }
        }
    }
    McNemar {
        method: method.into(),
        reference: reference.into(),
        pairs,
        only_method: b,
        only_reference: c,
        p_value: exact_p_value(b, c),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_p_values_match_the_binomial() {
        assert_eq!(exact_p_value(0, 0), 1.0);
        // 0 against 5: 2 x 0.5^5.
        assert!((exact_p_value(0, 5) - 0.0625).abs() < 1e-12);
        assert!((exact_p_value(5, 0) - 0.0625).abs() < 1e-12);
        // 1 against 9: 2 x (1 + 10) / 1024.
        assert!((exact_p_value(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        assert_eq!(exact_p_value(4, 4), 1.0);
        // Large n stays finite and tiny.
        assert!(exact_p_value(300, 20) < 1e-40);
    }

    #[test]
    fn only_paired_episodes_count() {
        let m = [(1, true), (2, true), (3, false), (4, true)];
        let r = [(1, false), (2, true), (3, true), (5, false)];
        let t = mcnemar("nav", "policy", &m, &r);
        assert_eq!((t.pairs, t.only_method, t.only_reference), (3, 1, 1));
        assert_eq!(t.p_value, 1.0);
    }
}
