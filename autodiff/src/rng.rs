//! The one seeded PRNG of matr: SplitMix64 (Steele, Lea & Flood 2014), used both as a stream
//! (RANSAC samples, scene layout, augmentation) and as a counter-based hash (per-pixel noise,
//! texture lattices, per-sample streams), so results never depend on how rayon schedules work.
//! Same seed, same bits, on every platform. Not for cryptography.

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// The SplitMix64 output function: a bijective 64-bit mixer.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hashes a key together with a seed (order matters), e.g. `hash2(seed, pixel_index)`.
#[inline]
pub fn hash2(seed: u64, key: u64) -> u64 {
    mix64(seed.wrapping_mul(GOLDEN) ^ mix64(key.wrapping_add(GOLDEN)))
}

/// Uniform in [0, 1) from the top 24 bits of a hash (f32 precision is enough for textures).
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    // Through i32/i64: unsigned-to-float conversion is a multi-instruction sequence on x86-64.
    (h >> 40) as i32 as f32 * (1.0 / (1u64 << 24) as f32)
}

/// Uniform in [0, 1) from the top 53 bits of a hash.
#[inline]
pub fn unit_f64(h: u64) -> f64 {
    (h >> 11) as i64 as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal sample from one hash (Box–Muller on its two 32-bit halves).
#[inline]
pub fn normal_from_hash(h: u64) -> f64 {
    let u1 = ((h >> 32) as f64 + 1.0) / 4_294_967_297.0; // in (0, 1): log never sees 0
    let u2 = (h & 0xFFFF_FFFF) as f64 / 4_294_967_296.0;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// An approximately standard normal sample from one hash: the Irwin–Hall sum of four 16-bit
/// uniforms, rescaled. Tails stop at ±3.46σ, which is fine for sensor noise, and it costs no
/// transcendental functions (Box–Muller was a tenth of a noisy render).
#[inline]
pub fn approx_normal_from_hash(h: u64) -> f64 {
    let sum = (h & 0xFFFF) + (h >> 16 & 0xFFFF) + (h >> 32 & 0xFFFF) + (h >> 48);
    // Each uniform has mean 0.5 and variance 1/12, so the sum of four has variance 1/3.
    (sum as f64 / 65536.0 - 2.0) * 3.0f64.sqrt()
}

/// A sequential SplitMix64 stream.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// A generator for item `index` of pass `epoch` of a seeded stream, independent of how many
    /// items came before, so that (say) sample 7 of epoch 3 gets the same numbers whichever
    /// thread loads it and when.
    pub fn for_item(seed: u64, epoch: u64, index: u64) -> Self {
        SplitMix64::new(hash2(hash2(seed, epoch), index))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix64(self.state)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        unit_f64(self.next_u64())
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Uniform integer in [0, n) for n > 0 (Lemire's multiply-shift; the bias is below 2^-32 for
    /// the sizes used here, which is irrelevant for sampling).
    pub fn below(&mut self, n: usize) -> usize {
        debug_assert!(n > 0);
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Uniform f32 in [lo, hi) (parameter initialisation, test tensors).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next_f64() as f32
    }

    /// `n` f32 values uniform in [lo, hi).
    pub fn uniform_vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.next_f64() < p
    }

    /// A uniformly random permutation of 0..n (Fisher–Yates).
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut p: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            p.swap(i, self.below(i + 1));
        }
        p
    }

    /// Standard normal sample (Box–Muller on two draws; the second value of the pair is discarded
    /// to keep the state simple).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // in (0, 1], so ln is finite
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// An independent child stream, so adding draws to one part of the generator does not shift
    /// every later part (the scene layout stays stable when, say, the camera path changes).
    pub fn fork(&mut self) -> SplitMix64 {
        SplitMix64::new(mix64(self.next_u64() ^ 0x5DEE_CE66_D1CE_4E5B))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_reference_splitmix64_stream() {
        // First outputs of the reference C implementation (Vigna, splitmix64.c) seeded with 0.
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(r.next_u64(), 0x06C4_5D18_8009_454F);
    }

    #[test]
    fn normal_samples_have_unit_moments() {
        let n = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for i in 0..n {
            let x = normal_from_hash(hash2(3, i));
            s1 += x;
            s2 += x * x;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        // Standard error of the mean is 1/sqrt(n) ≈ 0.0022 and of the variance ≈ 0.0032: 4σ bounds.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.013, "variance {var}");
    }

    #[test]
    fn approximate_normal_has_unit_moments_and_bounded_tails() {
        let n = 200_000;
        let xs: Vec<f64> = (0..n)
            .map(|i| approx_normal_from_hash(hash2(8, i)))
            .collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.013, "variance {var}");
        assert!(xs.iter().all(|x| x.abs() <= 3.4642));
        // P(|x| > 2) is 4.55 % for a true normal and ≈ 4.2 % for Irwin–Hall(4).
        let tail = xs.iter().filter(|x| x.abs() > 2.0).count() as f64 / n as f64;
        assert!((0.035..0.05).contains(&tail), "{tail}");
    }

    #[test]
    fn permutation_is_a_permutation() {
        let mut p = SplitMix64::new(7351).permutation(1000);
        assert_ne!(p, (0..1000).collect::<Vec<_>>());
        p.sort_unstable();
        assert!(p.iter().enumerate().all(|(i, &v)| i == v));
    }

    #[test]
    fn below_stays_in_range_and_covers_it() {
        let mut r = SplitMix64::new(9);
        let mut seen = [0usize; 7];
        for _ in 0..7000 {
            seen[r.below(7)] += 1;
        }
        assert!(seen.iter().all(|&c| c > 800 && c < 1200), "{seen:?}");
    }
}
