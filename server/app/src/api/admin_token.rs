//! Refusing a weak admin token at start: the admin token opens every room, so it must
//! not be guessable. Only its hash is kept once the server runs (`lib::build`).

/// Fewest characters an admin token may have.
pub const MIN_ADMIN_TOKEN_CHARS: usize = 32;
/// Least information the token's own characters show (their empirical Shannon entropy
/// times the length): 32 random hex digits show about 115 bits, a word repeated or a
/// keyboard run far less.
const MIN_ADMIN_TOKEN_BITS: f64 = 96.0;

/// Why `token` is too weak to be the admin token, or `None` when it will do.
pub fn admin_token_weakness(token: &str) -> Option<String> {
    let chars: Vec<char> = token.chars().collect();
    if chars.len() < MIN_ADMIN_TOKEN_CHARS {
        return Some(format!(
            "it has {} characters; at least {MIN_ADMIN_TOKEN_CHARS} are needed",
            chars.len()
        ));
    }
    let mut counts = std::collections::HashMap::new();
    for c in &chars {
        *counts.entry(*c).or_insert(0usize) += 1;
    }
    let n = chars.len() as f64;
    let bits_per_char: f64 = counts
        .values()
        .map(|&k| {
            let p = k as f64 / n;
            -p * p.log2()
        })
        .sum();
    if bits_per_char * n < MIN_ADMIN_TOKEN_BITS {
        return Some(format!(
            "its characters repeat too much (about {:.0} bits; at least {MIN_ADMIN_TOKEN_BITS:.0} are needed)",
            bits_per_char * n
        ));
    }
    // Runs such as `abcdef…` or `13579…`: the same step between most neighbours.
    let steps: Vec<i64> = chars
        .windows(2)
        .map(|w| w[1] as i64 - w[0] as i64)
        .collect();
    let same_step = steps.windows(2).filter(|w| w[0] == w[1]).count();
    if 2 * same_step >= steps.len() {
        return Some("it is mostly a run of evenly spaced characters".into());
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_tokens_pass_and_weak_ones_are_refused_with_the_reason() {
        for strong in [
            "lds_3f9a0c17be52d8e46a1f0b9c7d2e5a83",
            "0f4c9a2e7b1d6e3a8c5f0b9d2e7a4c1f",
            "test-admin-7f3a9c1e5b2d8064a1f9e3c7b5d2",
        ] {
            assert_eq!(admin_token_weakness(strong), None, "{strong}");
        }
        for (weak, reason) in [
            ("test-admin-token", "characters"),
            ("", "characters"),
            ("aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "repeat"),
            ("passwordpasswordpasswordpassword", "repeat"),
            ("abcdefghijklmnopqrstuvwxyz0123456789", "run"),
        ] {
            let why = admin_token_weakness(weak).unwrap_or_else(|| panic!("{weak} passed"));
            assert!(why.contains(reason), "{weak}: {why}");
        }
    }
}
