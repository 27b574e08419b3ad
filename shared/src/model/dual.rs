//! Forward-mode dual numbers for the model kernel: a value and the tangents of a chunk of
//! `K` parameters, stepped through the very same kernel code as the forward run.
//!
//! The value part does exactly the IEEE operations of the `f64` kernel (same order, no
//! fusion, the same `pow`), so the residuals of a dual pass are bit for bit those of a plain
//! run; the tangents are the exact derivatives of the discrete scheme (explicit Euler or
//! Heun, with the valve clamps), not of the ODE. The tangent arrays are fixed-size and
//! element-wise, so the compiler holds them in SIMD registers (two, four or eight per vector
//! depending on the kernel the pass is compiled for) and the results do not depend on which.
//!
//! The model's kinks (docs/MODEL.md, "Exact Jacobians"): at a kink the derivative of the
//! branch the value takes is used, with ties going to the closed / zero side:
//! - `max0(x)`: derivative 1 where x > 0, else 0 (a closed valve or a clamped flow stays
//!   closed under a small change);
//! - `closed_valve`: a closed atrioventricular valve has zero derivative; an open one the
//!   derivative of its momentum balance;
//! - `abs(x)`: sign(x), +1 at 0 (it only appears as Q·|Q| and K·|d|, whose products are
//!   differentiable at 0 anyway);
//! - `x^e` (foramen ovale, e = 1/β > 1): 0 at x = 0, the one-sided derivative, which is also
//!   the limit;
//! - `sqrt`: its arguments (R² + K·d) are ≥ R² > 0, so it never sees its kink; 0 is taken
//!   at 0 for completeness.

use std::ops::{Add, Div, Mul, Sub};

use crate::model::fastmath::{ln_pos, pow_pos};
use crate::model::lanes::Real;

/// A value and `K` tangents.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dual<const K: usize> {
    pub v: f64,
    pub t: [f64; K],
}

impl<const K: usize> Dual<K> {
    /// A constant (zero tangents).
    #[inline(always)]
    pub fn constant(v: f64) -> Self {
        Self { v, t: [0.0; K] }
    }

    /// A variable: value `v`, tangent `d` in slot `slot`.
    #[inline(always)]
    pub fn seeded(v: f64, slot: usize, d: f64) -> Self {
        let mut t = [0.0; K];
        t[slot] = d;
        Self { v, t }
    }

    #[inline(always)]
    fn scaled(self, s: f64) -> [f64; K] {
        let mut t = self.t;
        for x in &mut t {
            *x *= s;
        }
        t
    }
}

impl<const K: usize> Add for Dual<K> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        let mut t = self.t;
        for i in 0..K {
            t[i] += o.t[i];
        }
        Self { v: self.v + o.v, t }
    }
}

impl<const K: usize> Sub for Dual<K> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        let mut t = self.t;
        for i in 0..K {
            t[i] -= o.t[i];
        }
        Self { v: self.v - o.v, t }
    }
}

impl<const K: usize> Mul for Dual<K> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        let mut t = [0.0; K];
        for i in 0..K {
            t[i] = self.v * o.t[i] + o.v * self.t[i];
        }
        Self { v: self.v * o.v, t }
    }
}

impl<const K: usize> Div for Dual<K> {
    type Output = Self;
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        let v = self.v / o.v;
        let inv = 1.0 / o.v;
        let mut t = [0.0; K];
        for i in 0..K {
            t[i] = (self.t[i] - v * o.t[i]) * inv;
        }
        Self { v, t }
    }
}

impl<const K: usize> Real for Dual<K> {
    #[inline(always)]
    fn splat(v: f64) -> Self {
        Self::constant(v)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        if s > 0.0 {
            Self {
                v: s,
                t: self.scaled(0.5 / s),
            }
        } else {
            Self::constant(s)
        }
    }
    #[inline(always)]
    fn abs(self) -> Self {
        if self.v < 0.0 {
            Self {
                v: self.v.abs(),
                t: self.scaled(-1.0),
            }
        } else {
            Self {
                v: self.v.abs(),
                t: self.t,
            }
        }
    }
    #[inline(always)]
    fn max0(self) -> Self {
        if self.v > 0.0 {
            self
        } else {
            Self::constant(0.0)
        }
    }
    #[inline(always)]
    fn powf(self, e: Self) -> Self {
        let v = pow_pos(self.v, e.v);
        if v == 0.0 {
            return Self::constant(0.0);
        }
        // d(x^e) = x^e·(e/x·dx + ln x·de).
        let a = v * (e.v / self.v);
        let b = v * ln_pos(self.v);
        let mut t = [0.0; K];
        for i in 0..K {
            t[i] = a * self.t[i] + b * e.t[i];
        }
        Self { v, t }
    }
    #[inline(always)]
    fn closed_valve(q: Self, a: Self, b: Self, v: Self) -> Self {
        if q.v <= 0.0 && a.v < b.v {
            Self::constant(0.0)
        } else {
            v
        }
    }
    /// By value (the tangent of the one chosen).
    #[inline(always)]
    fn smaller(self, o: Self) -> Self {
        if self.v < o.v { self } else { o }
    }
    #[inline(always)]
    fn larger(self, o: Self) -> Self {
        if self.v > o.v { self } else { o }
    }
}
