//! What a dwell's samples leave behind: the sufficient statistics of the fit, the in-dwell tests and the
//! verification, accumulated one sample at a time, so that a run holds a few hundred bytes per step
//! whatever its dwells' length. The raw samples stay in the recording, which holds every one.
//!
//! Per dwell, over the six channels `x = [ω̃ (deg/s); ã (g)]`:
//! - the count and the mean (the fit's step means);
//! - the co-moment `Σ (x − x̄)(x − x̄)ᵀ`: the in-dwell variance test, and the verification, whose
//!   compensation is affine in `x` (thesis eqs. 5.17, 5.18), so that the residuals' sum of squares and
//!   spread follow exactly from the mean and the co-moment (see [`crate::estimate::verify`]);
//! - the sums of [`DWELL_BLOCKS`] equal blocks of the planned dwell: the in-dwell mean test.
//!
//! Sums are taken about the dwell's first sample: the values summed are then noise-sized, and the
//! co-moment does not lose the digits that `Σx² − n x̄²` about zero would.

use nalgebra::{Matrix6, Vector3, Vector6};

/// Number of blocks the in-dwell mean test splits a dwell into.
pub const DWELL_BLOCKS: usize = 6;

/// Channel order of [`DwellStats`]: gyro x, y, z (deg/s), then accelerometer x, y, z (g).
pub const GYRO: std::ops::Range<usize> = 0..3;
pub const ACCEL: std::ops::Range<usize> = 3..6;

/// The running statistics of one dwell.
#[derive(Debug, Clone, PartialEq)]
pub struct DwellStats {
    n: u64,
    /// Samples per block: the planned dwell length over [`DWELL_BLOCKS`] (the rest of the dwell is in no
    /// block, as when the blocks are cut from the whole dwell).
    block_len: u64,
    shift: Vector6<f64>,
    /// Σ (x − shift).
    sum: Vector6<f64>,
    /// Boxed: step data travel in events and phases, which should stay small.
    moments: Box<Moments>,
}

#[derive(Debug, Clone, PartialEq)]
struct Moments {
    /// Σ (x − shift)(x − shift)ᵀ.
    cross: Matrix6<f64>,
    /// Σ (x − shift) over each block.
    blocks: [Vector6<f64>; DWELL_BLOCKS],
}

impl DwellStats {
    /// An empty dwell that is planned to have `planned_samples` samples (its blocks are cut from that).
    pub fn new(planned_samples: u64) -> DwellStats {
        DwellStats {
            n: 0,
            block_len: planned_samples / DWELL_BLOCKS as u64,
            shift: Vector6::zeros(),
            sum: Vector6::zeros(),
            moments: Box::new(Moments {
                cross: Matrix6::zeros(),
                blocks: [Vector6::zeros(); DWELL_BLOCKS],
            }),
        }
    }

    /// The statistics of a whole dwell given as its samples.
    pub fn from_samples(gyro_dps: &[[f64; 3]], accel_g: &[[f64; 3]]) -> DwellStats {
        let mut s = DwellStats::new(gyro_dps.len().min(accel_g.len()) as u64);
        for (w, f) in gyro_dps.iter().zip(accel_g) {
            s.push(*w, *f);
        }
        s
    }

    /// `n` identical samples: the step of a model without noise.
    pub fn constant(gyro_dps: [f64; 3], accel_g: [f64; 3], n: u64) -> DwellStats {
        let mut s = DwellStats::new(n);
        (0..n).for_each(|_| s.push(gyro_dps, accel_g));
        s
    }

    pub fn push(&mut self, gyro_dps: [f64; 3], accel_g: [f64; 3]) {
        let x = Vector6::new(
            gyro_dps[0],
            gyro_dps[1],
            gyro_dps[2],
            accel_g[0],
            accel_g[1],
            accel_g[2],
        );
        if self.n == 0 {
            self.shift = x;
        }
        let d = x - self.shift;
        if let Some(b) = self
            .n
            .checked_div(self.block_len)
            .and_then(|b| self.moments.blocks.get_mut(b as usize))
        {
            *b += d;
        }
        self.n += 1;
        self.sum += d;
        self.moments.cross += d * d.transpose();
    }

    /// Forgets every sample (a dwell that starts again); the plan stays.
    pub fn clear(&mut self) {
        *self = DwellStats {
            block_len: self.block_len,
            ..DwellStats::new(0)
        };
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The mean of the six channels (zeros for an empty dwell).
    pub fn mean(&self) -> Vector6<f64> {
        if self.n == 0 {
            return Vector6::zeros();
        }
        self.shift + self.sum / self.n as f64
    }

    pub fn mean_gyro_dps(&self) -> Vector3<f64> {
        self.mean().fixed_rows::<3>(GYRO.start).into()
    }

    pub fn mean_accel_g(&self) -> Vector3<f64> {
        self.mean().fixed_rows::<3>(ACCEL.start).into()
    }

    /// Σ (x − x̄)(x − x̄)ᵀ over the dwell.
    pub fn comoment(&self) -> Matrix6<f64> {
        if self.n == 0 {
            return Matrix6::zeros();
        }
        self.moments.cross - self.sum * self.sum.transpose() / self.n as f64
    }

    /// The sample variance of channel `ch` (0 with fewer than two samples).
    pub fn variance(&self, ch: usize) -> f64 {
        if self.n < 2 {
            return 0.0;
        }
        (self.comoment()[(ch, ch)] / (self.n - 1) as f64).max(0.0)
    }

    /// The sample standard deviation of the six channels.
    pub fn sigma(&self) -> Vector6<f64> {
        Vector6::from_fn(|ch, _| self.variance(ch).sqrt())
    }

    /// The means of channel `ch` over the dwell's [`DWELL_BLOCKS`] blocks, with the samples per block; `None`
    /// until every block is complete.
    pub fn block_means(&self, ch: usize) -> Option<([f64; DWELL_BLOCKS], u64)> {
        let len = self.block_len;
        (len > 0 && self.n >= len * DWELL_BLOCKS as u64).then(|| {
            (
                std::array::from_fn(|b| self.shift[ch] + self.moments.blocks[b][ch] / len as f64),
                len,
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A dwell with a large offset, a slow drift and noise: what the accumulator must get right to the
    /// digits of a two-pass computation over the samples.
    fn samples(n: usize) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut u = move || rng.random::<f64>() - 0.5;
        let gyro = (0..n)
            .map(|i| [200.0 + 0.01 * u(), -0.003 + 0.01 * u() + 1e-7 * i as f64, 0.01 * u()])
            .collect();
        let accel = (0..n)
            .map(|_| [1e-3 * u(), 0.6 + 1e-3 * u(), 0.8 + 1e-3 * u()])
            .collect();
        (gyro, accel)
    }

    fn column(g: &[[f64; 3]], a: &[[f64; 3]], ch: usize) -> Vec<f64> {
        if ch < 3 {
            g.iter().map(|v| v[ch]).collect()
        } else {
            a.iter().map(|v| v[ch - 3]).collect()
        }
    }

    #[test]
    fn statistics_equal_two_pass_ones_over_the_samples() {
        let (g, a) = samples(10_007);
        let s = DwellStats::from_samples(&g, &a);
        assert_eq!(s.len(), 10_007);
        let cols: Vec<Vec<f64>> = (0..6).map(|ch| column(&g, &a, ch)).collect();
        let means: Vec<f64> = cols.iter().map(|c| c.iter().sum::<f64>() / c.len() as f64).collect();
        for ch in 0..6 {
            assert!(
                (s.mean()[ch] - means[ch]).abs() <= 1e-12 * means[ch].abs().max(1e-3),
                "mean {ch}"
            );
            for k in 0..6 {
                let direct: f64 = cols[ch]
                    .iter()
                    .zip(&cols[k])
                    .map(|(x, y)| (x - means[ch]) * (y - means[k]))
                    .sum();
                let got = s.comoment()[(ch, k)];
                assert!(
                    (got - direct).abs() <= 1e-9 * direct.abs().max(1e-6),
                    "comoment {ch},{k}: {got} vs {direct}"
                );
            }
            let var = cols[ch].iter().map(|x| (x - means[ch]).powi(2)).sum::<f64>() / 10_006.0;
            assert!((s.variance(ch) / var - 1.0).abs() < 1e-9, "variance {ch}");
            // Blocks of 10007 / 6 = 1667 samples; the last 5 samples are in none.
            let (blocks, len) = s.block_means(ch).unwrap();
            assert_eq!(len, 1667);
            for (b, m) in blocks.iter().enumerate() {
                let seg = &cols[ch][b * 1667..(b + 1) * 1667];
                let direct = seg.iter().sum::<f64>() / 1667.0;
                assert!(
                    (m - direct).abs() <= 1e-12 * direct.abs().max(1e-3),
                    "block {b} of {ch}"
                );
            }
        }
    }

    #[test]
    fn blocks_wait_for_the_planned_dwell_and_clear_keeps_the_plan() {
        let mut s = DwellStats::new(60);
        (0..59).for_each(|i| s.push([i as f64; 3], [0.0; 3]));
        assert_eq!(s.block_means(0), None);
        s.push([59.0; 3], [0.0; 3]);
        let (m, len) = s.block_means(0).unwrap();
        assert_eq!((len, m), (10, [4.5, 14.5, 24.5, 34.5, 44.5, 54.5]));
        s.clear();
        assert!(s.is_empty() && s.block_means(0).is_none() && s.mean() == Vector6::zeros());
        (0..60).for_each(|_| s.push([7.0; 3], [1.0; 3]));
        assert_eq!(s.block_means(2).unwrap(), ([7.0; 6], 10));
        assert_eq!((s.variance(0), s.mean_accel_g()), (0.0, Vector3::repeat(1.0)));
    }
}
