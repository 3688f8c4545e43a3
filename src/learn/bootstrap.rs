//! The bootstrap of an ensemble: member k of K fits on a resample of D in which step s counts
//! Poisson(1)-many times (the online bootstrap of Oza and Russell), drawn from a hash of
//! (seed, k, s) rather than a random generator, so every refit of every member sees the same
//! resample of the steps it has already seen, whatever order the pages arrive in.

/// A step's identity for the bootstrap: a hash (FNV-1a) of its observation's little-endian
/// bytes (the bytes the store keeps), so the resample depends on the data alone, not on the
/// row ids other runs' steps interleave with.
pub fn step_key(observation: &[f32]) -> u64 {
    step_key_of(observation.iter().copied())
}

/// [`step_key`] of the values `observation` yields, without collecting them.
pub fn step_key_of(observation: impl Iterator<Item = f32>) -> u64 {
    observation
        .flat_map(|v| v.to_le_bytes())
        .fold(0xCBF2_9CE4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3)
        })
}

/// How many times the step with key `key` ([`step_key`]) counts in ensemble member
/// `member`: 1 without an ensemble, else a Poisson(1) draw from a hash of (seed, member,
/// step), the online bootstrap.
pub fn bootstrap_weight(seed: u64, member: usize, members: usize, key: u64) -> f64 {
    if members <= 1 {
        return 1.0;
    }
    let mut z = seed ^ (member as u64).wrapping_mul(0xD1B5_4A32_D192_ED03) ^ key;
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let u = (z >> 11) as f64 / (1u64 << 53) as f64;
    // Inverse CDF of Poisson(1): P(k) = e⁻¹ / k!.
    let mut k = 0u32;
    let mut p = (-1.0f64).exp();
    let mut cdf = p;
    while u > cdf && k < 12 {
        k += 1;
        p /= f64::from(k);
        cdf += p;
    }
    f64::from(k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bootstrap_weights_are_poisson_one_and_repeatable() {
        let n = 20_000;
        let weights: Vec<f64> = (0..n).map(|id| bootstrap_weight(7, 2, 5, id)).collect();
        let mean = weights.iter().sum::<f64>() / n as f64;
        let zeros = weights.iter().filter(|&&w| w == 0.0).count() as f64 / n as f64;
        assert!((mean - 1.0).abs() < 0.03, "mean {mean}");
        assert!((zeros - (-1.0f64).exp()).abs() < 0.02, "P(0) = {zeros}");
        assert_eq!(
            bootstrap_weight(7, 2, 5, 123),
            bootstrap_weight(7, 2, 5, 123)
        );
        assert_ne!(
            (0..50)
                .map(|id| bootstrap_weight(7, 0, 5, id))
                .collect::<Vec<_>>(),
            (0..50)
                .map(|id| bootstrap_weight(7, 1, 5, id))
                .collect::<Vec<_>>(),
            "members resample differently"
        );
        assert_eq!(
            bootstrap_weight(7, 0, 1, 99),
            1.0,
            "no ensemble, no resampling"
        );
    }

    #[test]
    fn a_step_key_hashes_the_stored_bytes() {
        // FNV-1a over the little-endian bytes, as the store keeps them.
        let bytes: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let fnv = bytes.iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &b| {
            (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3)
        });
        assert_eq!(step_key(&[1.5, -2.0]), fnv);
        assert_ne!(step_key(&[1.5, -2.0]), step_key(&[-2.0, 1.5]));
    }
}
