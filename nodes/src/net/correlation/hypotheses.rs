//! The disparity hypotheses of a cascade stage: the first stage's fixed range and later stages centred on the previous disparity.

use super::*;

/// The disparity hypotheses of one cascade stage: `h_k = origin + (k - D/2) * increment`,
/// `k = 0..D` (integer `D/2`).
#[derive(Clone, Debug)]
pub struct Hypotheses {
    /// (B, 1, h, w) centre of the hypotheses (detached).
    pub origin: Tensor<4>,
    /// D.
    pub count: usize,
    pub increment: f64,
}

impl Hypotheses {
    /// Stage 1: the origin is shifted so the hypotheses are exactly `k * increment`
    /// (reference `shift=True`: `origin = max(disp, D/2 * incr)` with disp = 0).
    pub fn first_stage(
        device: &Device,
        batch: usize,
        height: usize,
        width: usize,
        count: usize,
        increment: f64,
    ) -> Self {
        let centre = ((count / 2) as f64 * increment) as f32;
        Hypotheses {
            origin: Tensor::full([batch, 1, height, width], centre, device),
            count,
            increment,
        }
    }

    /// Later stages: hypotheses centred on the current disparity (B, 1, h, w),
    /// which is detached (reference `disps_input=disp.detach()`).
    pub fn around(disparity: Tensor<4>, count: usize, increment: f64) -> Self {
        Hypotheses {
            origin: disparity.detach(),
            count,
            increment,
        }
    }

    /// `(k - D/2) * increment` in f32, as the reference computes it
    /// (`(arange(D) - D // 2) * incre` on a float32 tensor).
    pub fn offset(&self, k: usize) -> f32 {
        (k as f32 - (self.count / 2) as f32) * self.increment as f32
    }

    /// (B, len, h, w) hypotheses `k` in `range`.
    pub fn values(&self, range: Range<usize>) -> Tensor<4> {
        let offsets: Vec<f32> = range.clone().map(|k| self.offset(k)).collect();
        let offsets = Tensor::<4>::from_data(
            TensorData::new(offsets, [1, range.len(), 1, 1]),
            &self.origin.device(),
        );
        self.origin.clone() + offsets
    }
}
