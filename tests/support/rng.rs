//! The tests' one random number generator: ChaCha8 from a `u64` seed, the generator the
//! simulator (`slamd::sim`) draws from, so a test's numbers do not depend on a home-made
//! recurrence and are the same on every platform. A test that panics while its generator is
//! alive prints the seed on stderr; `TestRng::seeded(seed)` replays the same draws.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded generator with the few draws the tests use.
pub struct TestRng {
    seed: u64,
    rng: ChaCha8Rng,
}

impl TestRng {
    /// The generator of `seed` (stream 0).
    pub fn seeded(seed: u64) -> Self {
        Self {
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The seed it was made from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Uniform in [0, 1), 53 random bits.
    pub fn unit(&mut self) -> f64 {
        self.rng.gen::<f64>()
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

impl Drop for TestRng {
    /// A failing test's random inputs can be replayed: the panic unwinds through here.
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!(
                "test rng: this thread panicked with TestRng::seeded({}) alive",
                self.seed
            );
        }
    }
}

#[test]
fn seeded_generators_repeat_and_differ() {
    let draws = |seed| {
        let mut r = TestRng::seeded(seed);
        assert_eq!(r.seed(), seed);
        (0..64).map(|_| r.unit()).collect::<Vec<_>>()
    };
    assert_eq!(draws(7), draws(7));
    assert_ne!(draws(7), draws(8));
    assert!(draws(7).iter().all(|u| (0.0..1.0).contains(u)));
}
