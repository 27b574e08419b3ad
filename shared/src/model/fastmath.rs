//! A fast, portable `x^e` for the foramen-ovale law (A24), the one transcendental call in
//! a model step.
//!
//! Why not `f64::powf`: glibc's `pow` costs about 30 ns a call here (a third of a forward
//! run), cannot run in the SIMD lanes of a batch, and may differ in the last bit between
//! CPU variants of the library. This one is exp(e·ln x) by the classical table method
//! (ln: x = 2^k·m, m ≈ c_i from a 128-entry table, ln(1 + r) by a degree-7 polynomial;
//! exp: t = (j + 128·k)·ln2/128 + r, 2^(j/128) from a table, e^r by a degree-5
//! polynomial), with plain IEEE arithmetic and bit operations only: the same bits on every
//! machine and in every lane, and a short dependency chain (the foramen ovale sits on the
//! critical path of a step). The tables are computed at compile time, by slow exact-to-the-ulp
//! series, not by the platform's libm. Relative error about 1e-15, tested against `powf`.

const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // ln 2, top 32 bits
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // ln 2 − LN2_HI
/// Table size of both reductions.
const N: usize = 128;
/// 1.5·2^52: adding and subtracting it rounds to the nearest integer.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

struct Tables {
    /// About 1/c_i for c_i = 1 + (i + ½)/N, rounded to 24 bits.
    inv_c: [f64; N],
    /// −ln(inv_c_i) split in two for extra precision.
    neg_ln_inv_c_hi: [f64; N],
    neg_ln_inv_c_lo: [f64; N],
    /// 2^(j/N).
    exp2_j: [f64; N],
}

/// ln by the atanh series, accurate to an ulp (used only to build the tables).
const fn ln_slow(x: f64) -> (f64, f64) {
    // x in [0.5, 2]: ln x = 2·atanh((x − 1)/(x + 1)), summed until the terms vanish.
    let s = (x - 1.0) / (x + 1.0);
    let z = s * s;
    let mut term = s;
    let mut sum = 0.0;
    let mut k = 1.0;
    while term > 1e-40 || term < -1e-40 {
        sum += term / k;
        term *= z;
        k += 2.0;
    }
    let v = 2.0 * sum;
    // The hi/lo split: hi keeps 32 bits so that the sum k·ln2_hi + hi is exact.
    let hi = f64::from_bits(v.to_bits() & 0xffff_ffff_0000_0000);
    (hi, v - hi)
}

/// 2^(j/N) by the exponential series, accurate to an ulp (table building only).
const fn exp2_slow(j: usize) -> f64 {
    let r = j as f64 / N as f64 * std::f64::consts::LN_2;
    let mut term = 1.0;
    let mut sum = 0.0;
    let mut k = 1.0;
    while term > 1e-40 {
        sum += term;
        term *= r / k;
        k += 1.0;
    }
    sum
}

/// The tables, built at compile time.
static TABLES: Tables = build_tables();

const fn build_tables() -> Tables {
    let mut t = Tables {
        inv_c: [0.0; N],
        neg_ln_inv_c_hi: [0.0; N],
        neg_ln_inv_c_lo: [0.0; N],
        exp2_j: [0.0; N],
    };
    let mut i = 0;
    while i < N {
        let c = 1.0 + (i as f64 + 0.5) / N as f64;
        // Round 1/c to 20 bits: then r = m·inv_c − 1 is exact enough and ln(inv_c)
        // is the log of the number actually used.
        let inv = 1.0 / c;
        let inv = f64::from_bits(inv.to_bits() & 0xffff_ffff_f000_0000);
        t.inv_c[i] = inv;
        let (hi, lo) = ln_slow(inv);
        t.neg_ln_inv_c_hi[i] = -hi;
        t.neg_ln_inv_c_lo[i] = -lo;
        t.exp2_j[i] = exp2_slow(i);
        i += 1;
    }
    t
}

/// x^e for x ≥ 0 and e > 0 (0^e = 0; a subnormal x gives 0 too).
///
/// Not inlined on purpose: inlined into the model step, LLVM's SLP vectorizer has been
/// seen to miscompile this kind of bit-level code (rustc 1.95); a call costs a few cycles.
#[inline(never)]
pub fn pow_pos(x: f64, e: f64) -> f64 {
    let t = &TABLES;
    let bits = x.to_bits();
    // x = 2^k·m with m in [1, 2); the table index is the top 7 bits of the mantissa.
    let k = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let i = ((bits >> (52 - 7)) & (N as u64 - 1)) as usize;
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let r = m * t.inv_c[i] - 1.0; // |r| < 1/256
    // ln(1 + r) = r − r²/2 + r³/3 − … , to r^7 (|r^8/8| < 2e-20).
    let r2 = r * r;
    let p_hi = (-1.0 / 2.0) + r * (1.0 / 3.0);
    let p_mid = (-1.0 / 4.0) + r * (1.0 / 5.0);
    let p_lo = (-1.0 / 6.0) + r * (1.0 / 7.0);
    let poly = p_hi + r2 * (p_mid + r2 * p_lo);
    let kf = k as f64;
    let ln_hi = kf * LN2_HI + t.neg_ln_inv_c_hi[i];
    let ln_lo = kf * LN2_LO + t.neg_ln_inv_c_lo[i] + (r + r2 * poly);
    let y = e * (ln_hi + ln_lo);
    // exp(y): y = (128·q + j)·ln2/128 + s.
    // Not `clamp`: min/max map NaN to a bound, exactly as minpd/maxpd in `pow_pos2`.
    #[allow(clippy::manual_clamp)]
    let y = y.min(709.0).max(-745.0);
    let shifted = y * (N as f64 / std::f64::consts::LN_2) + ROUND_MAGIC;
    let nf = shifted - ROUND_MAGIC;
    let n = shifted.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i64;
    let s = (y - nf * (LN2_HI / N as f64)) - nf * (LN2_LO / N as f64);
    let j = (n & (N as i64 - 1)) as usize;
    let q = n >> 7;
    // e^s to s^5 (|s| ≤ 0.0028: s^6/720 < 1e-18).
    let s2 = s * s;
    let e_s = 1.0 + (s + s2 * ((0.5 + s * (1.0 / 6.0)) + s2 * ((1.0 / 24.0) + s * (1.0 / 120.0))));
    let scale = f64::from_bits(((q.max(-1022) + 1023) as u64) << 52);
    let out = t.exp2_j[j] * e_s * scale;
    if x < f64::MIN_POSITIVE || q < -1022 {
        0.0
    } else {
        out
    }
}

/// [`pow_pos`] of two pairs at once in an SSE2 register, with exactly the same
/// operations lane by lane, hence bit for bit the same results (tested).
///
/// The floating-point chain runs in both lanes together; the few integer steps (exponent
/// and table index extraction, the final scaling) are done per lane.
#[cfg(target_arch = "x86_64")]
#[inline(never)]
pub fn pow_pos2(x: [f64; 2], e: [f64; 2]) -> [f64; 2] {
    use std::arch::x86_64::*;
    let t = &TABLES;
    let front = |x: f64| {
        let bits = x.to_bits();
        let k = ((bits >> 52) & 0x7ff) as i64 - 1023;
        let i = ((bits >> (52 - 7)) & (N as u64 - 1)) as usize;
        let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
        (k as f64, i, m)
    };
    let (k0, i0, m0) = front(x[0]);
    let (k1, i1, m1) = front(x[1]);
    // SAFETY: SSE2 is part of the x86-64 baseline; the only memory accesses are the stores
    // into the local arrays below.
    unsafe {
        let set = |a: f64, b: f64| _mm_set_pd(b, a);
        let c = |v: f64| _mm_set1_pd(v);
        let (add, sub, mul) = (
            |a, b| _mm_add_pd(a, b),
            |a, b| _mm_sub_pd(a, b),
            |a, b| _mm_mul_pd(a, b),
        );
        let m = set(m0, m1);
        let r = sub(mul(m, set(t.inv_c[i0], t.inv_c[i1])), c(1.0));
        let r2 = mul(r, r);
        let p_hi = add(c(-1.0 / 2.0), mul(r, c(1.0 / 3.0)));
        let p_mid = add(c(-1.0 / 4.0), mul(r, c(1.0 / 5.0)));
        let p_lo = add(c(-1.0 / 6.0), mul(r, c(1.0 / 7.0)));
        let poly = add(p_hi, mul(r2, add(p_mid, mul(r2, p_lo))));
        let kf = set(k0, k1);
        let ln_hi = add(
            mul(kf, c(LN2_HI)),
            set(t.neg_ln_inv_c_hi[i0], t.neg_ln_inv_c_hi[i1]),
        );
        let ln_lo = add(
            add(
                mul(kf, c(LN2_LO)),
                set(t.neg_ln_inv_c_lo[i0], t.neg_ln_inv_c_lo[i1]),
            ),
            add(r, mul(r2, poly)),
        );
        let y = mul(_mm_loadu_pd(e.as_ptr()), add(ln_hi, ln_lo));
        // minpd/maxpd return the second operand on NaN, as f64::min/max do here.
        let y = _mm_max_pd(_mm_min_pd(y, c(709.0)), c(-745.0));
        let shifted = add(mul(y, c(N as f64 / std::f64::consts::LN_2)), c(ROUND_MAGIC));
        let nf = sub(shifted, c(ROUND_MAGIC));
        let s = sub(
            sub(y, mul(nf, c(LN2_HI / N as f64))),
            mul(nf, c(LN2_LO / N as f64)),
        );
        let s2 = mul(s, s);
        let inner = add(
            add(c(0.5), mul(s, c(1.0 / 6.0))),
            mul(s2, add(c(1.0 / 24.0), mul(s, c(1.0 / 120.0)))),
        );
        let e_s = add(c(1.0), add(s, mul(s2, inner)));
        let mut sh = [0.0f64; 2];
        _mm_storeu_pd(sh.as_mut_ptr(), shifted);
        let back = |sh: f64| {
            let n = sh.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i64;
            let j = (n & (N as i64 - 1)) as usize;
            let q = n >> 7;
            let scale = f64::from_bits(((q.max(-1022) + 1023) as u64) << 52);
            (j, q, scale)
        };
        let (j0, q0, sc0) = back(sh[0]);
        let (j1, q1, sc1) = back(sh[1]);
        let out = mul(mul(set(t.exp2_j[j0], t.exp2_j[j1]), e_s), set(sc0, sc1));
        let mut o = [0.0f64; 2];
        _mm_storeu_pd(o.as_mut_ptr(), out);
        let zero = |x: f64, q: i64| x < f64::MIN_POSITIVE || q < -1022;
        [
            if zero(x[0], q0) { 0.0 } else { o[0] },
            if zero(x[1], q1) { 0.0 } else { o[1] },
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pow_matches_std_over_the_foramen_range() {
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let x = 1e-6 + i as f64 * 2.5e-4; // (Δp/K_FO) from 0 to 50
            for e in [1.0, 1.6, 2.5, 1.0 / 0.9] {
                let want = x.powf(e);
                worst = worst.max(((pow_pos(x, e) - want) / want).abs());
            }
        }
        assert!(worst < 4e-15, "pow rel err {worst:e}");
        assert_eq!(pow_pos(0.0, 1.6), 0.0);
        assert_eq!(pow_pos(1.0, 1.6), 1.0);
        assert_eq!(pow_pos(4.0, 0.5), 2.0);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn paired_pow_is_bit_identical_to_scalar() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let specials = [
            0.0,
            1.0,
            4.0,
            1e-310,
            1e-300,
            1e300,
            f64::MIN_POSITIVE,
            0.37,
        ];
        for k in 0..200_000 {
            let x = if k < specials.len() {
                specials[k]
            } else {
                // Log-uniform over [1e-12, 1e6].
                10f64.powf(-12.0 + 18.0 * (next() >> 11) as f64 / (1u64 << 53) as f64)
            };
            let x2 = f64::from_bits(next() >> 2) % 1e4;
            let e = [1.6, 0.5 + 2.0 * (next() >> 11) as f64 / (1u64 << 53) as f64];
            let got = pow_pos2([x, x2], e);
            assert_eq!(got[0].to_bits(), pow_pos(x, e[0]).to_bits(), "{x}^{}", e[0]);
            assert_eq!(
                got[1].to_bits(),
                pow_pos(x2, e[1]).to_bits(),
                "{x2}^{}",
                e[1]
            );
        }
    }
}
