//! The number types the model kernel is written over: `f64` for one run and [`Lanes`] for
//! several parameter sets stepped together in SIMD lanes.
//!
//! Every operation is element-wise IEEE arithmetic (or `pow` called per lane), so a run in
//! lane `i` of a batch gives bit-for-bit the same result as the same run alone: batching is
//! invisible in the results, which is what lets the farm cut work any way it likes.

use std::ops::{Add, Div, Mul, Sub};

/// What the model kernel needs of a number type.
pub trait Real:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self>
{
    fn splat(v: f64) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    /// max(self, 0), with the sign of zero of `0.0`.
    fn max0(self) -> Self;
    /// self^e for self ≥ 0 (see [`crate::model::fastmath::pow_pos`]).
    fn powf(self, e: Self) -> Self;
    /// 0 where `q ≤ 0 and a < b` (a closed one-way valve), else `v`.
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self;
    /// `self < o ? self : o` per lane (x86's `minpd`).
    fn smaller(self, o: Self) -> Self;
    /// `self > o ? self : o` per lane (x86's `maxpd`).
    fn larger(self, o: Self) -> Self;
}

impl Real for f64 {
    #[inline(always)]
    fn splat(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn max0(self) -> Self {
        if self > 0.0 { self } else { 0.0 }
    }
    #[inline(always)]
    fn powf(self, e: Self) -> Self {
        crate::model::fastmath::pow_pos(self, e)
    }
    #[inline(always)]
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
        if q <= 0.0 && a < b { 0.0 } else { v }
    }
    #[inline(always)]
    fn smaller(self, o: Self) -> Self {
        if self < o { self } else { o }
    }
    #[inline(always)]
    fn larger(self, o: Self) -> Self {
        if self > o { self } else { o }
    }
}

/// Number of lanes of a batch.
pub const LANES: usize = 4;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `LANES` values stepped together. On x86-64, two SSE2 registers (SSE2 is part of the
/// baseline, so no runtime detection): four independent runs interleaved fill the gaps of a
/// step's long dependency chain. Elsewhere a plain array.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub struct Lanes(__m128d, __m128d);

#[cfg(not(target_arch = "x86_64"))]
#[derive(Clone, Copy)]
pub struct Lanes([f64; LANES]);

impl std::fmt::Debug for Lanes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.to_array().fmt(f)
    }
}

impl PartialEq for Lanes {
    fn eq(&self, o: &Self) -> bool {
        self.to_array() == o.to_array()
    }
}

// SAFETY (every `unsafe` block of this module): SSE2 is part of the x86-64 baseline, so the
// intrinsics are always available; the only memory they touch is the `[f64; LANES]` at hand.
#[cfg(target_arch = "x86_64")]
mod imp {
    use super::*;

    macro_rules! lane_op {
        ($tr:ident, $f:ident, $intr:ident) => {
            impl $tr for Lanes {
                type Output = Lanes;
                #[inline(always)]
                fn $f(self, o: Lanes) -> Lanes {
                    unsafe { Lanes($intr(self.0, o.0), $intr(self.1, o.1)) }
                }
            }
        };
    }
    lane_op!(Add, add, _mm_add_pd);
    lane_op!(Sub, sub, _mm_sub_pd);
    lane_op!(Mul, mul, _mm_mul_pd);
    lane_op!(Div, div, _mm_div_pd);

    impl Lanes {
        #[inline(always)]
        pub fn from_array(a: [f64; LANES]) -> Lanes {
            unsafe { Lanes(_mm_loadu_pd(a.as_ptr()), _mm_loadu_pd(a.as_ptr().add(2))) }
        }
        #[inline(always)]
        pub fn to_array(self) -> [f64; LANES] {
            let mut a = [0.0; LANES];
            unsafe {
                _mm_storeu_pd(a.as_mut_ptr(), self.0);
                _mm_storeu_pd(a.as_mut_ptr().add(2), self.1);
            }
            a
        }
    }

    impl Real for Lanes {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            unsafe { Lanes(_mm_set1_pd(v), _mm_set1_pd(v)) }
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { Lanes(_mm_sqrt_pd(self.0), _mm_sqrt_pd(self.1)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            unsafe {
                let sign = _mm_set1_pd(-0.0);
                Lanes(_mm_andnot_pd(sign, self.0), _mm_andnot_pd(sign, self.1))
            }
        }
        #[inline(always)]
        fn max0(self) -> Self {
            // maxpd returns its second operand unless the first is greater: `x > 0 ? x : 0`,
            // exactly the scalar rule (NaN and -0.0 give +0.0).
            unsafe {
                let z = _mm_setzero_pd();
                Lanes(_mm_max_pd(self.0, z), _mm_max_pd(self.1, z))
            }
        }
        #[inline(always)]
        fn powf(self, e: Self) -> Self {
            let (x, e) = (self.to_array(), e.to_array());
            let lo = crate::model::fastmath::pow_pos2([x[0], x[1]], [e[0], e[1]]);
            let hi = crate::model::fastmath::pow_pos2([x[2], x[3]], [e[2], e[3]]);
            Lanes::from_array([lo[0], lo[1], hi[0], hi[1]])
        }
        #[inline(always)]
        fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
            // All-ones where `q <= 0 && a < b` (false for NaN, as in the scalar rule).
            unsafe {
                let z = _mm_setzero_pd();
                let c0 = _mm_and_pd(_mm_cmple_pd(q.0, z), _mm_cmplt_pd(a.0, b.0));
                let c1 = _mm_and_pd(_mm_cmple_pd(q.1, z), _mm_cmplt_pd(a.1, b.1));
                Lanes(_mm_andnot_pd(c0, v.0), _mm_andnot_pd(c1, v.1))
            }
        }
        #[inline(always)]
        fn smaller(self, o: Self) -> Self {
            unsafe { Lanes(_mm_min_pd(self.0, o.0), _mm_min_pd(self.1, o.1)) }
        }
        #[inline(always)]
        fn larger(self, o: Self) -> Self {
            unsafe { Lanes(_mm_max_pd(self.0, o.0), _mm_max_pd(self.1, o.1)) }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::*;

    macro_rules! lane_op {
        ($tr:ident, $f:ident, $op:tt) => {
            impl $tr for Lanes {
                type Output = Lanes;
                #[inline(always)]
                fn $f(self, o: Lanes) -> Lanes {
                    Lanes(std::array::from_fn(|i| self.0[i] $op o.0[i]))
                }
            }
        };
    }
    lane_op!(Add, add, +);
    lane_op!(Sub, sub, -);
    lane_op!(Mul, mul, *);
    lane_op!(Div, div, /);

    impl Lanes {
        #[inline(always)]
        pub fn from_array(a: [f64; LANES]) -> Lanes {
            Lanes(a)
        }
        #[inline(always)]
        pub fn to_array(self) -> [f64; LANES] {
            self.0
        }
        #[inline(always)]
        fn map(self, f: impl Fn(f64) -> f64) -> Lanes {
            Lanes(std::array::from_fn(|i| f(self.0[i])))
        }
    }

    impl Real for Lanes {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            Lanes([v; LANES])
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            self.map(f64::sqrt)
        }
        #[inline(always)]
        fn abs(self) -> Self {
            self.map(f64::abs)
        }
        #[inline(always)]
        fn max0(self) -> Self {
            self.map(<f64 as Real>::max0)
        }
        #[inline(always)]
        fn powf(self, e: Self) -> Self {
            Lanes(std::array::from_fn(|i| {
                crate::model::fastmath::pow_pos(self.0[i], e.0[i])
            }))
        }
        #[inline(always)]
        fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
            Lanes(std::array::from_fn(|i| {
                f64::closed_valve(q.0[i], a.0[i], b.0[i], v.0[i])
            }))
        }
        #[inline(always)]
        fn smaller(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|i| self.0[i].smaller(o.0[i])))
        }
        #[inline(always)]
        fn larger(self, o: Self) -> Self {
            Lanes(std::array::from_fn(|i| self.0[i].larger(o.0[i])))
        }
    }
}
