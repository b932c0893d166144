//! A tiny, value-stable pseudo-random generator for the benchmark.
//!
//! The benchmark must be reproducible from its seed across platforms and crate upgrades, so it
//! uses SplitMix64 (Steele et al. 2014), whose output sequence is fixed by definition, and derives
//! independent streams by hashing a textual tag (scan id, viewpoint id, purpose) into the seed.

/// SplitMix64: 64-bit state, one multiply-xorshift finaliser per output.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

/// The SplitMix64 finaliser: a bijective 64-bit mixer.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Derives a sub-seed from `seed` and a textual tag (FNV-1a over the tag, then mixed).
pub fn derive_seed(seed: u64, tag: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in tag.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    mix64(seed ^ mix64(h))
}

impl SplitMix64 {
    /// A generator whose stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// A generator for the stream named `tag` under `seed`.
    pub fn for_tag(seed: u64, tag: &str) -> Self {
        Self::new(derive_seed(seed, tag))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix64(self.state)
    }

    /// Uniform in [0, 1), 53 bits of precision.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n); `n` must be positive (returns 0 for n == 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// A uniformly chosen element (None for an empty slice).
    pub fn choose<'a, T>(&mut self, items: &'a [T]) -> Option<&'a T> {
        if items.is_empty() {
            None
        } else {
            items.get(self.below(items.len()))
        }
    }

    /// An index drawn with probability proportional to `weights` (None if all are zero).
    pub fn weighted(&mut self, weights: &[f64]) -> Option<usize> {
        let total: f64 = weights.iter().filter(|w| **w > 0.0).sum();
        if total <= 0.0 {
            return None;
        }
        let mut x = self.uniform() * total;
        for (i, w) in weights.iter().enumerate() {
            if *w > 0.0 {
                if x < *w {
                    return Some(i);
                }
                x -= *w;
            }
        }
        weights.iter().rposition(|w| *w > 0.0)
    }

    /// A standard normal sample (Box-Muller; used where exactness matters more than speed).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = self.below(i + 1);
            items.swap(i, j);
        }
    }

    /// Fills `out` with approximately normal noise of standard deviation `sigma`, cheaply: each
    /// value is the centred sum of four 16-bit uniforms (Irwin-Hall, variance 4/12), rescaled.
    pub fn fill_noise(&mut self, out: &mut [f32], sigma: f32) {
        const INV: f32 = 1.0 / 65536.0;
        let scale = sigma * 3.0f32.sqrt();
        for x in out.iter_mut() {
            let r = self.next_u64();
            let s = (r & 0xffff) as f32
                + ((r >> 16) & 0xffff) as f32
                + ((r >> 32) & 0xffff) as f32
                + (r >> 48) as f32;
            *x = (s * INV - 2.0) * scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_reference_values() {
        // SplitMix64 seeded with 1234567, computed independently with arbitrary-precision integers.
        let mut r = SplitMix64::new(1_234_567);
        assert_eq!(r.next_u64(), 6_457_827_717_110_365_317);
        assert_eq!(r.next_u64(), 3_203_168_211_198_807_973);
        assert_eq!(r.next_u64(), 9_817_491_932_198_370_423);
    }

    #[test]
    fn noise_has_the_requested_moments() {
        let mut r = SplitMix64::new(7);
        let mut v = vec![0f32; 200_000];
        r.fill_noise(&mut v, 0.5);
        let n = v.len() as f64;
        let mean = v.iter().map(|x| f64::from(*x)).sum::<f64>() / n;
        let var = v
            .iter()
            .map(|x| (f64::from(*x) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.01, "std {}", var.sqrt());
    }

    #[test]
    fn below_and_weighted_stay_in_range() {
        let mut r = SplitMix64::new(3);
        let mut counts = [0usize; 3];
        for _ in 0..30_000 {
            assert!(r.below(5) < 5);
            counts[r.weighted(&[1.0, 0.0, 3.0]).unwrap_or(1)] += 1;
        }
        assert_eq!(counts[1], 0);
        let share = counts[2] as f64 / 30_000.0;
        assert!((share - 0.75).abs() < 0.02, "share {share}");
        assert_eq!(r.weighted(&[0.0, 0.0]), None);
    }
}
