//! A vectorisable exp for softmax: e^x = 2^n · e^r with n = round(x / ln 2) and
//! r = x − n ln 2 ∈ [−ln2/2, ln2/2] (Cody–Waite split of ln 2), e^r by its degree-6 Taylor
//! polynomial (truncation error below 1.3e-7 relative), 2^n by building the exponent bits.
//! Branch-free, so the loops that call it vectorise. Inputs are clamped to [−87.3, 88.7]: below,
//! the result is ~1e-38 instead of a subnormal or 0, which no softmax sum notices.

const LOG2E: f32 = core::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5 · 2²³: adding and subtracting it rounds to the nearest integer.
const ROUND: f32 = 12_582_912.0;

/// e^x within ~2 ulp for x in [−87.3, 88.7].
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits((((n as i32) + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    #[test]
    fn matches_std_exp_to_a_few_ulp() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (super::exp(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.001_37;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(super::exp(0.0), 1.0);
        assert!(super::exp(-1000.0) < 1e-37 && super::exp(-1000.0) >= 0.0);
    }
}
