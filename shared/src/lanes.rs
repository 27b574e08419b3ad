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
    /// self^e for self ≥ 0 (see [`crate::fastmath::pow_pos`]).
    fn powf(self, e: Self) -> Self;
    /// 0 where `q ≤ 0 and a < b` (a closed one-way valve), else `v`.
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self;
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
        crate::fastmath::pow_pos(self, e)
    }
    #[inline(always)]
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
        if q <= 0.0 && a < b { 0.0 } else { v }
    }
}

/// Number of lanes of a batch.
pub const LANES: usize = 2;

/// `LANES` values stepped together.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
pub struct Lanes(pub [f64; LANES]);

macro_rules! lane_op {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for Lanes {
            type Output = Lanes;
            #[inline(always)]
            fn $f(self, o: Lanes) -> Lanes {
                let mut r = [0.0; LANES];
                for i in 0..LANES {
                    r[i] = self.0[i] $op o.0[i];
                }
                Lanes(r)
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
    fn map(self, f: impl Fn(f64) -> f64) -> Lanes {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = f(self.0[i]);
        }
        Lanes(r)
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
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = crate::fastmath::pow_pos(self.0[i], e.0[i]);
        }
        Lanes(r)
    }
    #[inline(always)]
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = f64::closed_valve(q.0[i], a.0[i], b.0[i], v.0[i]);
        }
        Lanes(r)
    }
}
