//! The scripted teacher's random stream: xoshiro256++ seeded through SplitMix64
//! (Blackman and Vigna, <https://prng.di.unimi.it/>).
//!
//! Written out here rather than taken from `rand`/`rand_chacha` for two reasons:
//! neither is in the workspace's lock file (nor in the offline cargo cache this
//! crate was written against), and a ten-line generator fixed in this file keeps a
//! seed's labels identical across dependency upgrades, which `rand` does not
//! promise for its value streams. Statistical quality is ample for Bernoulli draws.

/// SplitMix64: expands a `u64` seed into xoshiro's 256-bit state.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// xoshiro256++ 1.0.
#[derive(Debug, Clone)]
pub(crate) struct Xoshiro256PlusPlus {
    s: [u64; 4],
}

impl Xoshiro256PlusPlus {
    /// State = four consecutive SplitMix64 outputs of `seed` (never all zero).
    pub(crate) fn seed_from_u64(seed: u64) -> Self {
        let mut sm = SplitMix64::new(seed);
        Self { s: [sm.next_u64(), sm.next_u64(), sm.next_u64(), sm.next_u64()] }
    }

    /// The whole state, to checkpoint; `from_state` resumes the stream exactly.
    pub(crate) fn state(&self) -> [u64; 4] {
        self.s
    }

    /// None for the all-zero state, which xoshiro never leaves.
    pub(crate) fn from_state(s: [u64; 4]) -> Option<Self> {
        (s != [0; 4]).then_some(Self { s })
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform on [0, 1) with 53 random bits (multiples of 2^-53).
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_known_answer() {
        // The published first outputs of SplitMix64 seeded with 0.
        let mut sm = SplitMix64::new(0);
        assert_eq!(sm.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(sm.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(sm.next_u64(), 0x06C4_5D18_8009_454F);
    }

    #[test]
    fn xoshiro_known_answer() {
        // State (1, 2, 3, 4): the first outputs of the reference C code.
        let mut r = Xoshiro256PlusPlus { s: [1, 2, 3, 4] };
        assert_eq!(r.next_u64(), 41_943_041);
        assert_eq!(r.next_u64(), 58_720_359);
        assert_eq!(r.next_u64(), 3_588_806_011_781_223);
    }

    #[test]
    fn uniform_in_unit_interval_and_seeded() {
        let mut a = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut b = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut c = Xoshiro256PlusPlus::seed_from_u64(8);
        let mut mean = 0.0;
        let mut differs = false;
        for _ in 0..10_000 {
            let x = a.next_f64();
            assert!((0.0..1.0).contains(&x));
            assert_eq!(x.to_bits(), b.next_f64().to_bits());
            differs |= x != c.next_f64();
            mean += x / 10_000.0;
        }
        assert!(differs);
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
    }
}
