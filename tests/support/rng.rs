//! Deterministic pseudo-random numbers for the tests: a 64-bit linear congruential generator
//! (Knuth's MMIX constants) whose top 53 bits make each double. Every test that draws from it
//! depends on this exact sequence: its tolerances and expected figures were set with it.

/// The generator; the field is the state (the seed, to start with).
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [-1, 1): pseudo-noise.
    pub fn next(&mut self) -> f64 {
        self.unit() * 2.0 - 1.0
    }

    /// Uniform in [a, b).
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }

    /// Standard normal (Box-Muller, the cosine branch), from two draws.
    pub fn normal(&mut self) -> f64 {
        let (u, v) = (self.unit().max(1e-300), self.unit());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}
