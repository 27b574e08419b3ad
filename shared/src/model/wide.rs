//! The wide lane types of the AVX2 and AVX-512 kernels, and what the kernel's batch code
//! needs of any lane type.
//!
//! The wide types are crate-private: their operations are AVX2 / AVX-512 instructions, so
//! they may only be used inside the `#[target_feature]` entry points of the kernel, which
//! are called only when the CPU has been seen to have those features
//! ([`crate::model::simd::Kernel`]).

use crate::model::lanes::{LANES, Lanes, Real};

/// A batch of runs stepped together, lane by lane.
pub(crate) trait LaneVec: Real {
    const WIDTH: usize;
    fn from_fn(f: impl Fn(usize) -> f64) -> Self;
    /// Writes the `WIDTH` lanes to `out[..WIDTH]`.
    fn store(self, out: &mut [f64]);
    /// Reads the `WIDTH` lanes from `a[..WIDTH]`.
    fn load(a: &[f64]) -> Self;
}

impl LaneVec for Lanes {
    const WIDTH: usize = LANES;
    #[inline(always)]
    fn from_fn(f: impl Fn(usize) -> f64) -> Self {
        Lanes::from_array(std::array::from_fn(f))
    }
    #[inline(always)]
    fn store(self, out: &mut [f64]) {
        out[..LANES].copy_from_slice(&self.to_array());
    }
    #[inline(always)]
    fn load(a: &[f64]) -> Self {
        Lanes::from_array(a[..LANES].try_into().expect("LANES values"))
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{Avx2x8, Avx512x8};

// SAFETY (every `unsafe` block of this module): the types below are built only inside the
// kernel's `#[target_feature]` entry points, which run only where `Kernel::is_supported`
// has detected the features; the only memory touched is the slice or array at hand, whose
// length is checked.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::ops::{Add, Div, Mul, Sub};

    use super::LaneVec;
    use crate::model::fastmath::{pow_pos_x4, pow_pos_x8};
    use crate::model::lanes::Real;

    /// Eight runs in one 512-bit register.
    #[derive(Clone, Copy)]
    pub(crate) struct Avx512x8(__m512d);

    /// Eight runs in two 256-bit registers (two independent chains fill the pipeline).
    #[derive(Clone, Copy)]
    pub(crate) struct Avx2x8(__m256d, __m256d);

    macro_rules! ops512 {
        ($($tr:ident $f:ident $intr:ident),*) => {$(
            impl $tr for Avx512x8 {
                type Output = Self;
                #[inline(always)]
                fn $f(self, o: Self) -> Self {
                    unsafe { Self($intr(self.0, o.0)) }
                }
            }
        )*};
    }
    ops512!(Add add _mm512_add_pd, Sub sub _mm512_sub_pd, Mul mul _mm512_mul_pd, Div div _mm512_div_pd);

    macro_rules! ops256 {
        ($($tr:ident $f:ident $intr:ident),*) => {$(
            impl $tr for Avx2x8 {
                type Output = Self;
                #[inline(always)]
                fn $f(self, o: Self) -> Self {
                    unsafe { Self($intr(self.0, o.0), $intr(self.1, o.1)) }
                }
            }
        )*};
    }
    ops256!(Add add _mm256_add_pd, Sub sub _mm256_sub_pd, Mul mul _mm256_mul_pd, Div div _mm256_div_pd);

    impl Real for Avx512x8 {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            unsafe { Self(_mm512_set1_pd(v)) }
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { Self(_mm512_sqrt_pd(self.0)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            unsafe { Self(_mm512_abs_pd(self.0)) }
        }
        #[inline(always)]
        fn max0(self) -> Self {
            // vmaxpd returns its second operand unless the first is greater: `x > 0 ? x : 0`.
            unsafe { Self(_mm512_max_pd(self.0, _mm512_setzero_pd())) }
        }
        #[inline(always)]
        fn powf(self, e: Self) -> Self {
            unsafe { Self(pow_pos_x8(self.0, e.0)) }
        }
        #[inline(always)]
        fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
            // Ordered comparisons: false for NaN, as in the scalar rule.
            unsafe {
                let closed = _mm512_cmp_pd_mask::<_CMP_LE_OQ>(q.0, _mm512_setzero_pd())
                    & _mm512_cmp_pd_mask::<_CMP_LT_OQ>(a.0, b.0);
                Self(_mm512_maskz_mov_pd(!closed, v.0))
            }
        }
        #[inline(always)]
        fn smaller(self, o: Self) -> Self {
            unsafe { Self(_mm512_min_pd(self.0, o.0)) }
        }
        #[inline(always)]
        fn larger(self, o: Self) -> Self {
            unsafe { Self(_mm512_max_pd(self.0, o.0)) }
        }
    }

    impl LaneVec for Avx512x8 {
        const WIDTH: usize = 8;
        #[inline(always)]
        fn from_fn(f: impl Fn(usize) -> f64) -> Self {
            let a: [f64; 8] = std::array::from_fn(f);
            unsafe { Self(_mm512_loadu_pd(a.as_ptr())) }
        }
        #[inline(always)]
        fn store(self, out: &mut [f64]) {
            assert!(out.len() >= 8);
            unsafe { _mm512_storeu_pd(out.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn load(a: &[f64]) -> Self {
            assert!(a.len() >= 8);
            unsafe { Self(_mm512_loadu_pd(a.as_ptr())) }
        }
    }

    impl Real for Avx2x8 {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            unsafe { Self(_mm256_set1_pd(v), _mm256_set1_pd(v)) }
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { Self(_mm256_sqrt_pd(self.0), _mm256_sqrt_pd(self.1)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            unsafe {
                let sign = _mm256_set1_pd(-0.0);
                Self(
                    _mm256_andnot_pd(sign, self.0),
                    _mm256_andnot_pd(sign, self.1),
                )
            }
        }
        #[inline(always)]
        fn max0(self) -> Self {
            unsafe {
                let z = _mm256_setzero_pd();
                Self(_mm256_max_pd(self.0, z), _mm256_max_pd(self.1, z))
            }
        }
        #[inline(always)]
        fn powf(self, e: Self) -> Self {
            unsafe { Self(pow_pos_x4(self.0, e.0), pow_pos_x4(self.1, e.1)) }
        }
        #[inline(always)]
        fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
            unsafe {
                let z = _mm256_setzero_pd();
                let c0 = _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_LE_OQ>(q.0, z),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(a.0, b.0),
                );
                let c1 = _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_LE_OQ>(q.1, z),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(a.1, b.1),
                );
                Self(_mm256_andnot_pd(c0, v.0), _mm256_andnot_pd(c1, v.1))
            }
        }
        #[inline(always)]
        fn smaller(self, o: Self) -> Self {
            unsafe { Self(_mm256_min_pd(self.0, o.0), _mm256_min_pd(self.1, o.1)) }
        }
        #[inline(always)]
        fn larger(self, o: Self) -> Self {
            unsafe { Self(_mm256_max_pd(self.0, o.0), _mm256_max_pd(self.1, o.1)) }
        }
    }

    impl LaneVec for Avx2x8 {
        const WIDTH: usize = 8;
        #[inline(always)]
        fn from_fn(f: impl Fn(usize) -> f64) -> Self {
            let a: [f64; 8] = std::array::from_fn(f);
            unsafe {
                Self(
                    _mm256_loadu_pd(a.as_ptr()),
                    _mm256_loadu_pd(a.as_ptr().add(4)),
                )
            }
        }
        #[inline(always)]
        fn store(self, out: &mut [f64]) {
            assert!(out.len() >= 8);
            unsafe {
                _mm256_storeu_pd(out.as_mut_ptr(), self.0);
                _mm256_storeu_pd(out.as_mut_ptr().add(4), self.1);
            }
        }
        #[inline(always)]
        fn load(a: &[f64]) -> Self {
            assert!(a.len() >= 8);
            unsafe {
                Self(
                    _mm256_loadu_pd(a.as_ptr()),
                    _mm256_loadu_pd(a.as_ptr().add(4)),
                )
            }
        }
    }
}
