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

/// ln x for a normal x > 0 by the same table reduction as [`pow_pos`] (the tangent of the
/// foramen-ovale law with respect to its exponent needs it). Error a few 1e-16 (tested ≤ 2e-15);
/// plain IEEE operations, so the same bits everywhere.
#[inline(never)]
pub fn ln_pos(x: f64) -> f64 {
    let t = &TABLES;
    let bits = x.to_bits();
    let k = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let i = ((bits >> (52 - 7)) & (N as u64 - 1)) as usize;
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let r = m * t.inv_c[i] - 1.0;
    let r2 = r * r;
    let p_hi = (-1.0 / 2.0) + r * (1.0 / 3.0);
    let p_mid = (-1.0 / 4.0) + r * (1.0 / 5.0);
    let p_lo = (-1.0 / 6.0) + r * (1.0 / 7.0);
    let poly = p_hi + r2 * (p_mid + r2 * p_lo);
    let kf = k as f64;
    let ln_hi = kf * LN2_HI + t.neg_ln_inv_c_hi[i];
    let ln_lo = kf * LN2_LO + t.neg_ln_inv_c_lo[i] + (r + r2 * poly);
    ln_hi + ln_lo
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

    #[test]
    fn ln_matches_std() {
        for i in 1..100_000 {
            let x = i as f64 * 7.3e-4;
            let want = x.ln();
            let got = ln_pos(x);
            assert!(
                (got - want).abs() <= 2e-15 * want.abs().max(1.0),
                "ln {x}: {got} vs {want}"
            );
        }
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

/// [`pow_pos`] of eight lanes in an AVX-512 register: exactly the same floating-point
/// operations lane by lane (hence the same bits, tested); the integer steps and table
/// look-ups are done with AVX-512 integer instructions and gathers.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
pub unsafe fn pow_pos_x8(
    x: std::arch::x86_64::__m512d,
    e: std::arch::x86_64::__m512d,
) -> std::arch::x86_64::__m512d {
    use std::arch::x86_64::*;
    let t = &TABLES;
    let c = |v: f64| _mm512_set1_pd(v);
    let ci = |v: i64| _mm512_set1_epi64(v);
    let bits = _mm512_castpd_si512(x);
    let kbits = _mm512_and_si512(_mm512_srli_epi64::<52>(bits), ci(0x7ff));
    // Exact: |k| < 2^11.
    let kf = _mm512_cvtepi64_pd(_mm512_sub_epi64(kbits, ci(1023)));
    let i = _mm512_and_si512(_mm512_srli_epi64::<{ 52 - 7 }>(bits), ci(N as i64 - 1));
    let m = _mm512_castsi512_pd(_mm512_or_si512(
        _mm512_and_si512(bits, ci(0x000f_ffff_ffff_ffff)),
        ci(0x3ff0_0000_0000_0000),
    ));
    // SAFETY: every index is below N, the length of the tables.
    let (inv_c, ln_hi_i, ln_lo_i) = unsafe {
        (
            _mm512_i64gather_pd::<8>(i, t.inv_c.as_ptr()),
            _mm512_i64gather_pd::<8>(i, t.neg_ln_inv_c_hi.as_ptr()),
            _mm512_i64gather_pd::<8>(i, t.neg_ln_inv_c_lo.as_ptr()),
        )
    };
    let (add, sub, mul) = (_mm512_add_pd, _mm512_sub_pd, _mm512_mul_pd);
    let r = sub(mul(m, inv_c), c(1.0));
    let r2 = mul(r, r);
    let p_hi = add(c(-1.0 / 2.0), mul(r, c(1.0 / 3.0)));
    let p_mid = add(c(-1.0 / 4.0), mul(r, c(1.0 / 5.0)));
    let p_lo = add(c(-1.0 / 6.0), mul(r, c(1.0 / 7.0)));
    let poly = add(p_hi, mul(r2, add(p_mid, mul(r2, p_lo))));
    let ln_hi = add(mul(kf, c(LN2_HI)), ln_hi_i);
    let ln_lo = add(add(mul(kf, c(LN2_LO)), ln_lo_i), add(r, mul(r2, poly)));
    let y = mul(e, add(ln_hi, ln_lo));
    // vminpd/vmaxpd return the second operand on NaN, as f64::min/max do in `pow_pos`.
    let y = _mm512_max_pd(_mm512_min_pd(y, c(709.0)), c(-745.0));
    let shifted = add(mul(y, c(N as f64 / std::f64::consts::LN_2)), c(ROUND_MAGIC));
    let nf = sub(shifted, c(ROUND_MAGIC));
    let n = _mm512_sub_epi64(
        _mm512_castpd_si512(shifted),
        ci(ROUND_MAGIC.to_bits() as i64),
    );
    let s = sub(
        sub(y, mul(nf, c(LN2_HI / N as f64))),
        mul(nf, c(LN2_LO / N as f64)),
    );
    let j = _mm512_and_si512(n, ci(N as i64 - 1));
    let q = _mm512_srai_epi64::<7>(n);
    let s2 = mul(s, s);
    let inner = add(
        add(c(0.5), mul(s, c(1.0 / 6.0))),
        mul(s2, add(c(1.0 / 24.0), mul(s, c(1.0 / 120.0)))),
    );
    let e_s = add(c(1.0), add(s, mul(s2, inner)));
    let scale = _mm512_castsi512_pd(_mm512_slli_epi64::<52>(_mm512_add_epi64(
        _mm512_max_epi64(q, ci(-1022)),
        ci(1023),
    )));
    // SAFETY: j < N.
    let exp2 = unsafe { _mm512_i64gather_pd::<8>(j, t.exp2_j.as_ptr()) };
    let out = mul(mul(exp2, e_s), scale);
    let zero = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(x, c(f64::MIN_POSITIVE))
        | _mm512_cmplt_epi64_mask(q, ci(-1022));
    _mm512_maskz_mov_pd(!zero, out)
}

/// [`pow_pos`] of four lanes in an AVX2 register, with the same floating-point operations
/// lane by lane (the same bits, tested). AVX2 has no 64-bit arithmetic shift, maximum or
/// integer-to-double conversion: they are done exactly by offsets and the 2^52 trick.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub unsafe fn pow_pos_x4(
    x: std::arch::x86_64::__m256d,
    e: std::arch::x86_64::__m256d,
) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    let t = &TABLES;
    let c = |v: f64| _mm256_set1_pd(v);
    let ci = |v: i64| _mm256_set1_epi64x(v);
    let bits = _mm256_castpd_si256(x);
    let kbits = _mm256_and_si256(_mm256_srli_epi64::<52>(bits), ci(0x7ff));
    // kbits as a double, exactly (kbits < 2^11 sits in the mantissa of 2^52), minus 1023:
    // the same value as the scalar `(kbits − 1023) as f64`.
    let two52 = 4_503_599_627_370_496.0;
    let kf = _mm256_sub_pd(
        _mm256_sub_pd(
            _mm256_castsi256_pd(_mm256_or_si256(kbits, ci(0x4330_0000_0000_0000))),
            c(two52),
        ),
        c(1023.0),
    );
    let i = _mm256_and_si256(_mm256_srli_epi64::<{ 52 - 7 }>(bits), ci(N as i64 - 1));
    let m = _mm256_castsi256_pd(_mm256_or_si256(
        _mm256_and_si256(bits, ci(0x000f_ffff_ffff_ffff)),
        ci(0x3ff0_0000_0000_0000),
    ));
    // SAFETY: every index is below N, the length of the tables.
    let (inv_c, ln_hi_i, ln_lo_i) = unsafe {
        (
            _mm256_i64gather_pd::<8>(t.inv_c.as_ptr(), i),
            _mm256_i64gather_pd::<8>(t.neg_ln_inv_c_hi.as_ptr(), i),
            _mm256_i64gather_pd::<8>(t.neg_ln_inv_c_lo.as_ptr(), i),
        )
    };
    let (add, sub, mul) = (_mm256_add_pd, _mm256_sub_pd, _mm256_mul_pd);
    let r = sub(mul(m, inv_c), c(1.0));
    let r2 = mul(r, r);
    let p_hi = add(c(-1.0 / 2.0), mul(r, c(1.0 / 3.0)));
    let p_mid = add(c(-1.0 / 4.0), mul(r, c(1.0 / 5.0)));
    let p_lo = add(c(-1.0 / 6.0), mul(r, c(1.0 / 7.0)));
    let poly = add(p_hi, mul(r2, add(p_mid, mul(r2, p_lo))));
    let ln_hi = add(mul(kf, c(LN2_HI)), ln_hi_i);
    let ln_lo = add(add(mul(kf, c(LN2_LO)), ln_lo_i), add(r, mul(r2, poly)));
    let y = mul(e, add(ln_hi, ln_lo));
    let y = _mm256_max_pd(_mm256_min_pd(y, c(709.0)), c(-745.0));
    let shifted = add(mul(y, c(N as f64 / std::f64::consts::LN_2)), c(ROUND_MAGIC));
    let nf = sub(shifted, c(ROUND_MAGIC));
    let n = _mm256_sub_epi64(
        _mm256_castpd_si256(shifted),
        ci(ROUND_MAGIC.to_bits() as i64),
    );
    let s = sub(
        sub(y, mul(nf, c(LN2_HI / N as f64))),
        mul(nf, c(LN2_LO / N as f64)),
    );
    let j = _mm256_and_si256(n, ci(N as i64 - 1));
    // n >> 7 (arithmetic) for |n| < 2^30: shift n + 2^30 logically, take 2^23 off.
    let q = _mm256_sub_epi64(
        _mm256_srli_epi64::<7>(_mm256_add_epi64(n, ci(1 << 30))),
        ci(1 << 23),
    );
    let s2 = mul(s, s);
    let inner = add(
        add(c(0.5), mul(s, c(1.0 / 6.0))),
        mul(s2, add(c(1.0 / 24.0), mul(s, c(1.0 / 120.0)))),
    );
    let e_s = add(c(1.0), add(s, mul(s2, inner)));
    let below = _mm256_cmpgt_epi64(ci(-1022), q); // q < −1022
    let qc = _mm256_blendv_epi8(q, ci(-1022), below);
    let scale = _mm256_castsi256_pd(_mm256_slli_epi64::<52>(_mm256_add_epi64(qc, ci(1023))));
    // SAFETY: j < N.
    let exp2 = unsafe { _mm256_i64gather_pd::<8>(t.exp2_j.as_ptr(), j) };
    let out = mul(mul(exp2, e_s), scale);
    let zero = _mm256_or_pd(
        _mm256_cmp_pd::<_CMP_LT_OQ>(x, c(f64::MIN_POSITIVE)),
        _mm256_castsi256_pd(below),
    );
    _mm256_andnot_pd(zero, out)
}

#[cfg(all(test, target_arch = "x86_64"))]
mod wide_tests {
    use super::*;
    use std::arch::x86_64::*;

    fn inputs() -> Vec<(f64, f64)> {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut v: Vec<(f64, f64)> = [
            0.0,
            1.0,
            4.0,
            1e-310,
            1e-300,
            1e300,
            f64::MIN_POSITIVE,
            0.37,
        ]
        .iter()
        .map(|&x| (x, 1.6))
        .collect();
        for _ in 0..100_000 {
            let x = 10f64.powf(-12.0 + 18.0 * (next() >> 11) as f64 / (1u64 << 53) as f64);
            let e = 0.5 + 2.0 * (next() >> 11) as f64 / (1u64 << 53) as f64;
            v.push((x, e));
        }
        v
    }

    #[test]
    fn avx512_pow_is_bit_identical_to_scalar() {
        if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512dq")) {
            return; // nothing to compare on this machine
        }
        for chunk in inputs().chunks_exact(8) {
            let x: [f64; 8] = std::array::from_fn(|l| chunk[l].0);
            let e: [f64; 8] = std::array::from_fn(|l| chunk[l].1);
            let mut o = [0.0; 8];
            // SAFETY: AVX-512F/DQ detected above.
            unsafe {
                let r = pow_pos_x8(_mm512_loadu_pd(x.as_ptr()), _mm512_loadu_pd(e.as_ptr()));
                _mm512_storeu_pd(o.as_mut_ptr(), r);
            }
            for l in 0..8 {
                assert_eq!(
                    o[l].to_bits(),
                    pow_pos(x[l], e[l]).to_bits(),
                    "{}^{}",
                    x[l],
                    e[l]
                );
            }
        }
    }

    #[test]
    fn avx2_pow_is_bit_identical_to_scalar() {
        if !is_x86_feature_detected!("avx2") {
            return;
        }
        for chunk in inputs().chunks_exact(4) {
            let x: [f64; 4] = std::array::from_fn(|l| chunk[l].0);
            let e: [f64; 4] = std::array::from_fn(|l| chunk[l].1);
            let mut o = [0.0; 4];
            // SAFETY: AVX2 detected above.
            unsafe {
                let r = pow_pos_x4(_mm256_loadu_pd(x.as_ptr()), _mm256_loadu_pd(e.as_ptr()));
                _mm256_storeu_pd(o.as_mut_ptr(), r);
            }
            for l in 0..4 {
                assert_eq!(
                    o[l].to_bits(),
                    pow_pos(x[l], e[l]).to_bits(),
                    "{}^{}",
                    x[l],
                    e[l]
                );
            }
        }
    }
}
