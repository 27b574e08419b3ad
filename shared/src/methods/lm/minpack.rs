//! MINPACK's numerical kernels for Levenberg–Marquardt, in f64 on nalgebra's dynamic
//! matrices: the scaled Euclidean norm `enorm`, the pivoted QR factorisation of the
//! Jacobian (`qrfac`), the linear least-squares solve with a diagonal (`qrsolv`) and the
//! search for the damping parameter λ (`lmpar`).
//!
//! The operations, and their order, are those of the `levenberg-marquardt` crate 0.15
//! (MIT licence, © 2020 rust-cv), so that an LM search built on them takes bit for bit the
//! crate's steps (`tests` in the parent module compare the two). What differs is the
//! shape: the factorised problem is plain serialisable data, so that a search can be
//! stopped between a Jacobian and its trial steps and resumed elsewhere.

use nalgebra::{DMatrix, DVector, Dim, Dyn, Matrix, U1, storage::Storage};
use serde::{Deserialize, Serialize};

/// Machine precision.
pub const EPSMCH: f64 = f64::EPSILON;
/// Smallest positive magnitude.
const DWARF: f64 = f64::MIN_POSITIVE;

/// The Euclidean norm, summed in three ranges so that it neither overflows nor underflows
/// (MINPACK's `enorm`).
pub fn enorm<R: Dim, S: Storage<f64, R, U1>>(v: &Matrix<f64, R, U1, S>) -> f64 {
    let mut s1 = 0.0;
    let mut s2 = 0.0;
    let mut s3 = 0.0;
    let mut x1max = 0.0;
    let mut x3max = 0.0;
    let agiant = f64::MAX.sqrt() / v.nrows() as f64;
    let rdwarf = DWARF.sqrt();
    for xi in v.iter() {
        let xabs = xi.abs();
        if xabs.is_nan() {
            return xabs;
        }
        if xabs >= agiant || xabs <= rdwarf {
            if xabs > rdwarf {
                // sum for large components
                if xabs > x1max {
                    s1 = 1.0 + s1 * (x1max / xabs).powi(2);
                    x1max = xabs;
                } else {
                    s1 += (xabs / x1max).powi(2);
                }
            } else if xabs > x3max {
                // sum for small components
                s3 = 1.0 + s3 * (x3max / xabs).powi(2);
                x3max = xabs;
            } else if xabs != 0.0 {
                s3 += (xabs / x3max).powi(2);
            }
        } else {
            s2 += xabs * xabs;
        }
    }
    if s1 != 0.0 {
        x1max * (s1 + (s2 / x1max) / x1max).sqrt()
    } else if s2 != 0.0 {
        (if s2 >= x3max {
            s2 * (1.0 + (x3max / s2) * (x3max * s3))
        } else {
            x3max * ((s2 / x3max) + (x3max * s3))
        })
        .sqrt()
    } else {
        x3max * s3.sqrt()
    }
}

/// The dot product, summed left to right (as MINPACK does; nalgebra's own sums otherwise).
fn dot<R: Dim, A: Storage<f64, R, U1>, B: Storage<f64, R, U1>>(
    a: &Matrix<f64, R, U1, A>,
    b: &Matrix<f64, R, U1, B>,
) -> f64 {
    let mut dot = 0.0;
    for (x, y) in a.iter().zip(b.iter()) {
        dot += *x * *y;
    }
    dot
}

/// `dot(c, w)` for every column `c` of `cols`, each summed in row order exactly as `dot`
/// sums it (so the same bits), eight columns at a time: eight independent chains of
/// additions instead of one keep the FPU busy, where one chain waits on each addition's
/// latency. This is most of the factorisation's time on a tall Jacobian (case B's L2
/// residuals: 16 125 rows).
fn dots_with<S: Storage<f64, Dyn, U1>, T: Storage<f64, Dyn, Dyn, RStride = U1>>(
    w: &Matrix<f64, Dyn, U1, S>,
    cols: &Matrix<f64, Dyn, Dyn, T>,
) -> Vec<f64> {
    const GROUP: usize = 8;
    let rows = w.nrows();
    let w: Vec<f64> = w.iter().copied().collect();
    assert_eq!(
        cols.nrows(),
        rows,
        "dots_with: a column and the reflection differ in length"
    );
    let mut out = Vec::with_capacity(cols.ncols());
    let mut start = 0;
    while start < cols.ncols() {
        let count = GROUP.min(cols.ncols() - start);
        let mut acc = [0.0; GROUP];
        if count == GROUP {
            let views: [_; GROUP] = std::array::from_fn(|g| cols.column(start + g));
            let c: [&[f64]; GROUP] = std::array::from_fn(|g| &views[g].as_slice()[..rows]);
            for (i, wi) in w.iter().enumerate() {
                for g in 0..GROUP {
                    acc[g] += c[g][i] * *wi;
                }
            }
        } else {
            for (g, a) in acc.iter_mut().enumerate().take(count) {
                *a = dot(&cols.column(start + g), &w_view(&w));
            }
        }
        out.extend_from_slice(&acc[..count]);
        start += count;
    }
    out
}

fn w_view(w: &[f64]) -> nalgebra::DVectorView<'_, f64> {
    nalgebra::DVectorView::from_slice(w, w.len())
}

/// The Jacobian factorised with column pivoting, J·P = Q·R, and Qᵀ·r: the linear
/// least-squares problem of one LM iteration, solved for any diagonal damping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lls {
    qt_b: DVector<f64>,
    /// R above the diagonal (the top n rows; the lower triangle is work space).
    upper_r: DMatrix<f64>,
    l_diag: DVector<f64>,
    permutation: Vec<usize>,
    /// The Jacobian's column norms.
    pub column_norms: DVector<f64>,
    work: DVector<f64>,
    /// Rows of the Jacobian.
    m: usize,
}

impl Lls {
    /// Factorises `a` (m×n) with column pivoting (LAPACK's xGEQPF) and applies Qᵀ to `b`.
    pub fn new(mut a: DMatrix<f64>, mut b: DVector<f64>) -> Self {
        let (m, n) = a.shape();
        let column_norms = DVector::from_iterator(n, a.column_iter().map(|c| enorm(&c)));
        let mut r_diag = column_norms.clone();
        let mut work = column_norms.clone();
        let mut permutation: Vec<usize> = (0..n).collect();
        for j in 0..m.min(n) {
            // pivot
            let kmax = r_diag.view_range(j.., ..).imax() + j;
            if kmax != j {
                a.swap_columns(j, kmax);
                permutation.swap(j, kmax);
                r_diag[kmax] = r_diag[j];
                work[kmax] = work[j];
            }
            // the Householder reflection w_j that reduces the j-th column
            let mut lower = a.rows_range_mut(j..);
            let (left, mut right) = lower.columns_range_pair_mut(j, j + 1..);
            let w_j = {
                let mut axis = left;
                let mut aj_norm = enorm(&axis);
                if aj_norm == 0.0 {
                    r_diag[j] = 0.0;
                    continue;
                }
                if axis[0].is_sign_negative() {
                    aj_norm = -aj_norm;
                }
                r_diag[j] = -aj_norm;
                axis /= aj_norm;
                axis[0] += 1.0;
                axis
            };
            // applied to the remaining columns
            let dots = dots_with(&w_j, &right);
            for ((k, mut col), dot) in right.column_iter_mut().enumerate().zip(dots) {
                let k = k + j + 1;
                col.axpy(-(dot / w_j[0]), &w_j, 1.0);
                // partial column norms, "LAPACK Working Note 176"
                if r_diag[k] == 0.0 {
                    continue;
                }
                let temp = (col[0] / r_diag[k]).powi(2);
                r_diag[k] *= f64::max(1.0 - temp, 0.0).sqrt();
                if 0.05 * (r_diag[k] / work[k]).powi(2) <= EPSMCH {
                    r_diag[k] = enorm(&col.view_range(1.., ..));
                    work[k] = r_diag[k];
                }
            }
        }
        // the first n entries of Qᵀ·b
        let mut qt_b = DVector::from_iterator(
            n,
            b.as_slice()
                .iter()
                .copied()
                .chain(std::iter::repeat(0.0))
                .take(n),
        );
        for j in 0..m.min(n) {
            let axis = a.view_range(j.., j);
            if axis[0] != 0.0 {
                let temp = -dot(&b.rows_range(j..), &axis) / axis[0];
                b.rows_range_mut(j..).axpy(temp, &axis, 1.0);
            }
            qt_b[j] = b[j];
        }
        a.set_diagonal(&r_diag.rows(0, m.min(n)));
        // Only the top n rows are read from here on.
        let upper_r = a.resize(n, n, 0.0);
        Self {
            qt_b,
            column_norms,
            upper_r,
            // work space: its content does not matter here
            l_diag: r_diag,
            permutation,
            work,
            m,
        }
    }

    /// max_j |(Jᵀ·b)_j| / ‖J_j‖ / ‖b‖: the scaled gradient's largest entry; `None` if NaN.
    pub fn max_a_t_b_scaled(&mut self, b_norm: f64) -> Option<f64> {
        let b = &mut self.work;
        b.copy_from(&self.qt_b);
        *b /= b_norm;
        let mut max = 0.0;
        for (j, col) in self.upper_r.column_iter().enumerate() {
            let scale = self.column_norms[self.permutation[j]];
            if scale == 0.0 {
                continue;
            }
            let sum = dot(&col.rows_range(..j + 1), &b.rows_range(..j + 1));
            let temp = (sum / scale).abs();
            if temp.is_nan() {
                return None;
            }
            max = f64::max(max, temp);
        }
        Some(max)
    }

    /// ‖J·x‖ and bᵀ·J·x.
    pub fn a_x_norm_and_dot(&mut self, x: &DVector<f64>) -> (f64, f64) {
        let norm = self.a_x_norm(x);
        // J·x = Q·R·Pᵀ·x, so bᵀ·J·x = (Qᵀ·b)ᵀ·(R·Pᵀ·x): `work` holds R·Pᵀ·x.
        let n = self.qt_b.len();
        (
            norm,
            dot(&self.qt_b.rows_range(..n), &self.work.rows_range(..n)),
        )
    }

    /// ‖J·x‖.
    pub fn a_x_norm(&mut self, x: &DVector<f64>) -> f64 {
        self.work.fill(0.0);
        for (i, (col, idx)) in self
            .upper_r
            .column_iter()
            .zip(self.permutation.iter())
            .enumerate()
        {
            self.work
                .rows_range_mut(..i + 1)
                .axpy(x[*idx], &col.rows_range(..i + 1), 1.0);
        }
        enorm(&self.work)
    }

    fn solve_with_diagonal(
        &mut self,
        diag: &DVector<f64>,
        mut out: DVector<f64>,
    ) -> (DVector<f64>, Cholesky<'_>) {
        out.copy_from(&self.qt_b);
        let mut rhs = self.eliminate_diag(diag, out);
        std::mem::swap(&mut self.work, &mut rhs);
        self.solve_after_elimination(rhs)
    }

    fn solve_with_zero_diagonal(&mut self) -> (DVector<f64>, Cholesky<'_>) {
        let n = self.upper_r.ncols();
        let l = self.upper_r.rows(0, n);
        self.work.copy_from(&self.qt_b);
        let rank = self.r_rank();
        self.work.rows_range_mut(rank..).fill(0.0);
        l.view_range(..rank, ..rank)
            .solve_upper_triangular_mut(&mut self.work.rows_range_mut(..rank));
        let mut x = DVector::zeros(n);
        for j in 0..n {
            x[self.permutation[j]] = self.work[j];
        }
        let chol = Cholesky {
            permutation: &self.permutation,
            l: &self.upper_r,
            work: &mut self.work,
            qt_b: &self.qt_b,
            lower: false,
            l_diag: &self.l_diag,
        };
        (x, chol)
    }

    fn is_non_singular(&self) -> bool {
        let n = self.upper_r.ncols();
        self.m.min(n) == n && !(0..n).any(|j| self.upper_r[(j, j)] == 0.0)
    }

    fn r_rank(&self) -> usize {
        let max_rank = self.m.min(self.upper_r.ncols());
        (0..max_rank)
            .map(|i| self.upper_r[(i, i)])
            .position(|v| v == 0.0)
            .unwrap_or(max_rank)
    }

    fn rank(&self) -> usize {
        self.l_diag
            .iter()
            .position(|&v| v == 0.0)
            .unwrap_or_else(|| self.l_diag.nrows())
    }

    fn solve_after_elimination(&mut self, mut x: DVector<f64>) -> (DVector<f64>, Cholesky<'_>) {
        let rank = self.rank();
        let rhs = &mut self.work;
        rhs.rows_range_mut(rank..).fill(0.0);
        let n = self.upper_r.ncols();
        let l = self.upper_r.view((0, 0), (n, n));
        // solve Lᵀ·x = rhs
        for j in (0..rank).rev() {
            let dot = dot(
                &l.view_range(j + 1..rank, j),
                &rhs.view_range(j + 1..rank, 0),
            );
            rhs[j] = (rhs[j] - dot) / self.l_diag[j];
        }
        for j in 0..n {
            x[self.permutation[j]] = rhs[j];
        }
        let chol = Cholesky {
            l: &self.upper_r,
            work: &mut self.work,
            permutation: &self.permutation,
            qt_b: &self.qt_b,
            lower: true,
            l_diag: &self.l_diag,
        };
        (x, chol)
    }

    /// Eliminates the diagonal D from [R; D] by Givens rotations (MINPACK's `qrsolv`).
    fn eliminate_diag(&mut self, diag: &DVector<f64>, mut rhs: DVector<f64>) -> DVector<f64> {
        let n = self.upper_r.ncols();
        // Only the lower triangle is used here: R^T, overwritten step by step with L.
        let mut r_and_l = self.upper_r.view_mut((0, 0), (n, n));
        r_and_l.fill_lower_triangle_with_upper_triangle();
        let mut r_and_l = self.upper_r.rows_mut(0, n);
        // R's diagonal, restored at the end.
        for j in 0..n {
            self.work[j] = r_and_l[(j, j)];
        }
        let p5 = 0.5;
        let p25 = 0.25;
        for j in 0..n {
            let diag_entry = diag[self.permutation[j]];
            if diag_entry != 0.0 {
                self.l_diag[j] = diag_entry;
                self.l_diag.rows_range_mut(j + 1..).fill(0.0);
                let mut qtbpj = 0.0;
                for k in j..n {
                    if self.l_diag[k] == 0.0 {
                        continue;
                    }
                    let r_kk = r_and_l[(k, k)];
                    // the Givens rotation
                    let (sin, cos) = if r_kk.abs() < self.l_diag[k].abs() {
                        let cot = r_kk / self.l_diag[k];
                        let sin = p5 / (p25 + p25 * (cot * cot)).sqrt();
                        (sin, sin * cot)
                    } else {
                        let tan = self.l_diag[k] / r_kk;
                        let cos = p5 / (p25 + p25 * (tan * tan)).sqrt();
                        (cos * tan, cos)
                    };
                    // the modified diagonal element of R and (Qᵀ·b, 0)
                    r_and_l[(k, k)] = cos * r_kk + sin * self.l_diag[k];
                    let rhs_k = rhs[k];
                    let temp = cos * rhs_k + sin * qtbpj;
                    qtbpj = -sin * rhs_k + cos * qtbpj;
                    rhs[k] = temp;
                    // the transformation accumulated in the row of L
                    for i in k + 1..n {
                        let r_ik = r_and_l[(i, k)];
                        let temp = cos * r_ik + sin * self.l_diag[i];
                        self.l_diag[i] = -sin * r_ik + cos * self.l_diag[i];
                        r_and_l[(i, k)] = temp;
                    }
                }
            }
            self.l_diag[j] = r_and_l[(j, j)];
            r_and_l[(j, j)] = self.work[j];
        }
        rhs
    }
}

/// The triangular factor of a solve, borrowed from [`Lls`].
struct Cholesky<'a> {
    permutation: &'a [usize],
    l: &'a DMatrix<f64>,
    work: &'a mut DVector<f64>,
    qt_b: &'a DVector<f64>,
    lower: bool,
    l_diag: &'a DVector<f64>,
}

impl Cholesky<'_> {
    fn solve(&mut self, mut rhs: DVector<f64>) -> DVector<f64> {
        for i in 0..self.work.nrows() {
            self.work[i] = rhs[self.permutation[i]];
        }
        let n = self.work.nrows();
        let l = self.l.rows(0, n);
        if self.lower {
            for j in 0..n {
                self.work[j] /= self.l_diag[j];
                let x = self.work[j];
                self.work
                    .view_range_mut(j + 1.., 0)
                    .axpy(-x, &l.view_range(j + 1.., j), 1.0);
            }
        } else {
            for (j, col) in l.column_iter().enumerate() {
                let sum = dot(&self.work.rows_range(..j), &col.rows_range(..j));
                self.work[j] = (self.work[j] - sum) / col[j];
            }
        }
        std::mem::swap(self.work, &mut rhs);
        rhs
    }

    fn mul_qt_b(&mut self, mut out: DVector<f64>) -> DVector<f64> {
        out.fill(0.0);
        let n = self.work.nrows();
        let l = self.l.rows(0, n);
        if self.lower {
            for (i, col) in l.column_iter().enumerate() {
                out.rows_range_mut(i + 1..)
                    .axpy(self.qt_b[i], &col.rows_range(i + 1..), 1.0);
                out[i] += self.qt_b[i] * self.l_diag[i];
            }
        } else {
            for (i, col) in l.column_iter().enumerate() {
                out[i] = dot(&self.qt_b.rows_range(..i + 1), &col.rows_range(..i + 1));
            }
        }
        out
    }
}

/// A step of the trust-region subproblem.
pub struct Step {
    pub step: DVector<f64>,
    pub lambda: f64,
    /// ‖D·p‖.
    pub dp_norm: f64,
}

/// The damping λ and the step p with ‖D·p‖ ≈ `delta` (MINPACK's `lmpar`: Moré's Newton
/// iteration on λ, at most 10 solves).
pub fn lmpar(lls: &mut Lls, diag: &DVector<f64>, delta: f64, initial_lambda: f64) -> Step {
    const P1: f64 = 0.1;
    let is_non_singular = lls.is_non_singular();
    let (mut p, mut l) = lls.solve_with_zero_diagonal();
    let mut diag_p = p.component_mul(diag);
    let mut diag_p_norm = enorm(&diag_p);
    let mut fp = diag_p_norm - delta;
    if fp <= delta * P1 {
        // p is feasible with λ = 0
        return Step {
            step: p,
            lambda: 0.0,
            dp_norm: diag_p_norm,
        };
    }
    // λ > 0 with ‖D·p‖ = delta, by an approximate Newton iteration
    let mut lambda_lower = if is_non_singular {
        p.copy_from(&diag_p);
        p /= diag_p_norm;
        for (p, d) in p.iter_mut().zip(diag.iter()) {
            *p *= *d;
        }
        p = l.solve(p);
        let norm = enorm(&p);
        ((fp / delta) / norm) / norm
    } else {
        0.0
    };
    let gnorm;
    let mut lambda_upper = {
        // ‖(J·D⁻¹)ᵀ·r‖ / delta
        p = l.mul_qt_b(p);
        for j in 0..p.nrows() {
            p[j] /= diag[l.permutation[j]];
        }
        gnorm = enorm(&p);
        let upper = gnorm / delta;
        if upper == 0.0 {
            DWARF / f64::min(delta, P1)
        } else {
            upper
        }
    };
    let mut lambda = f64::min(f64::max(initial_lambda, lambda_lower), lambda_upper);
    if lambda == 0.0 {
        lambda = gnorm / diag_p_norm;
    }
    for iteration in 1.. {
        if lambda == 0.0 {
            lambda = f64::max(DWARF, lambda_upper * 0.001);
        }
        let l_sqrt = lambda.sqrt();
        diag_p.axpy(l_sqrt, diag, 0.0);
        let (p_new, mut l) = lls.solve_with_diagonal(&diag_p, p);
        p = p_new;
        diag_p = p.component_mul(diag);
        diag_p_norm = enorm(&diag_p);
        if iteration == 10 {
            break;
        }
        let fp_old = fp;
        fp = diag_p_norm - delta;
        if fp.abs() <= delta * P1
            || (lambda_lower == 0.0 && fp <= fp_old && fp_old.is_sign_negative())
        {
            break;
        }
        let newton_correction = {
            p.copy_from(&diag_p);
            p /= diag_p_norm;
            for (p, d) in p.iter_mut().zip(diag.iter()) {
                *p *= *d;
            }
            p = l.solve(p);
            let norm = enorm(&p);
            ((fp / delta) / norm) / norm
        };
        if fp.is_sign_positive() {
            lambda_lower = f64::max(lambda_lower, lambda);
        } else {
            lambda_upper = f64::min(lambda_upper, lambda);
        }
        lambda = f64::max(lambda_lower, lambda + newton_correction);
    }
    Step {
        step: p,
        lambda,
        dp_norm: diag_p_norm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn grouped_dots_are_the_sequential_dots_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        // 19 columns: two groups of eight and a remainder; magnitudes over 12 decades.
        let a = DMatrix::from_fn(1001, 19, |_, _| {
            rng.random_range(-1.0..1.0) * 10f64.powi(rng.random_range(-6..6))
        });
        let w = DVector::from_fn(1001, |i, _| a[(i, 3)] * 0.5 + 1e-3);
        let dots = dots_with(&w, &a);
        for (k, d) in dots.iter().enumerate() {
            assert_eq!(d.to_bits(), dot(&a.column(k), &w).to_bits(), "column {k}");
        }
    }
}
