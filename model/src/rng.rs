//! A small seeded generator: model init, flow noise and flow times must be
//! reproducible from a seed (candle's CPU `randn` cannot be seeded).

#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9e37_79b9_7f4a_7c15)
    }
    /// Independent stream for (seed, a, b): e.g. (training seed, step, purpose).
    pub fn derive(seed: u64, a: u64, b: u64) -> Self {
        let mut r = Rng::new(seed);
        let x = r.next_u64() ^ a.wrapping_mul(0xd1b5_4a32_d192_ed03);
        let mut r = Rng::new(x);
        Rng::new(r.next_u64() ^ b.wrapping_mul(0x94d0_49bb_1331_11eb))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal() as f32).collect()
    }
    /// pi0's flow-time distribution: Beta(1.5, 1) scaled to [0.001, 1].
    /// (CDF x^1.5, so x = u^(1/1.5).)
    pub fn flow_time(&mut self) -> f32 {
        (self.uniform().powf(1.0 / 1.5) * 0.999 + 0.001) as f32
    }
}
