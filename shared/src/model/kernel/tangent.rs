//! The tangent-linear Euler step: the exact derivative of a whole run along up to 72
//! parameters in one pass.
//!
//! A dual pass ([`crate::model::dual`]) recomputes the run's values with every chunk of
//! tangents and carries each parameter-dependent coefficient as a full dual number, so most
//! of its arithmetic multiplies zeros. Here each step is evaluated once in `f64` (the plain
//! run's own [`Model::increment`], so the values are bit for bit the forward run's) and its
//! linearisation is applied to the tangents in two parts:
//!
//! - the state part, `I + ∂(dt·f)/∂x` applied to a SIMD vector of [`LaneVec::WIDTH`]
//!   tangents at a time, branch-free, with the same rules at the kinks as the dual numbers
//!   (docs/MODEL.md, "Exact Jacobians"): as a sparse matrix of 107 entries
//!   ([`StepMatrix`], [`Model::matrix_step`]) on the steps that record nothing, and operation
//!   by operation with the outputs' tangents ([`Model::tangent_step`]) on the recorded cycle;
//! - each parameter's own part ([`Model::add_param_part`]): a parameter enters the step
//!   through the one or two coefficients it makes (`1/R`, `dt/C`, …), each multiplying one
//!   quantity, so its derivative there is a multiple of that product's value; carried
//!   through the rest of the step, it adds to a few increments (and outputs) in the
//!   parameter's lane only.
//!
//! Every lane does the same IEEE operations on its own tangent and on values shared by all
//! lanes, so a column does not depend on the kernel, the width of its vector, or which other
//! columns share its pass (tested against the dual numbers and across kernels).

use super::{Model, Outputs, State, Ventricle};
use crate::model::params::{NUM_PARAMS, p};
use crate::model::tracings::{NUM_OUTPUTS, NUM_STATES, tr};
use crate::model::wide::LaneVec;

/// The step's values that its linearisation needs beyond the state, the increments and
/// the outputs: the branch each kink takes (as a factor of 0 or of the open branch's
/// derivative) and the derivatives of the nonlinear pieces.
#[derive(Debug, Clone, Copy)]
pub(super) struct Partials {
    left: VentriclePartials,
    right: VentriclePartials,
    /// Ductus venosus: sign of d (±1, +1 at 0), 0.5/√(R² + 4K|d|), 1/(R + √·), |d|, q.
    dv_sign: f64,
    dv_hs: f64,
    dv_inv: f64,
    dv_abs: f64,
    dv_q: f64,
    /// Foramen ovale: base max(p_IVC − p_LA, 0)/K; the power law's partial in its base (0
    /// where the flow is 0); ∂q/∂(p_IVC − p_LA).
    fo_base: f64,
    fo_a: f64,
    fo_dp: f64,
    /// Valves: dt/L, or 0 while closed; the coefficient of the flow's tangent in K·Q·|Q|
    /// and Q·|Q|.
    mitr_il: f64,
    mitr_c: f64,
    mitr_qq: f64,
    tric_il: f64,
    tric_c: f64,
    tric_qq: f64,
    da_c: f64,
    da_qq: f64,
    /// Whether the valve flow after the step is positive (the clamp passes its tangent).
    mitr_pass: bool,
    tric_pass: bool,
}

#[derive(Debug, Clone, Copy, Default)]
struct VentriclePartials {
    /// E_dia + E_sys·a, the coefficient of the volume.
    e: f64,
    open: bool,
    /// 1 where open (P* > p_art), else 0.
    open_f: f64,
    d: f64,
    hs: f64,
    inv: f64,
    q: f64,
}

/// `(q·sgn q + |q|·k, q·|q|)` for `k·q·|q|` as the kernel evaluates it, `(k·q)·|q|`: the
/// coefficient of q's tangent and (times k) the derivative along ln k.
#[inline(always)]
fn q_abs_q(k: f64, q: f64) -> (f64, f64) {
    let sgn = if q < 0.0 { -1.0 } else { 1.0 };
    (k * q * sgn + q.abs() * k, q * q.abs())
}

impl Model<f64> {
    /// The linearisation's values at state `x` (before the step), ventricular activation `a`,
    /// outputs `y` and the state after the step `x1` (for the valve clamps).
    #[inline(always)]
    pub(super) fn partials(&self, x: &State, a: f64, y: &Outputs, x1: &State) -> Partials {
        let p_la = y[o::P_LA];
        let d_dv = x[tr::p_UV] - x[tr::p_IVC];
        let dv_abs = d_dv.abs();
        let dv_s = (self.r_dv2 + self.k4_dv * dv_abs).sqrt();
        let fo_diff = x[tr::p_IVC] - p_la;
        let fo_base = (if fo_diff > 0.0 { fo_diff } else { 0.0 }) * self.ik_fo;
        let fo = y[o::Q_FO];
        let (mitr_c, mitr_qq) = q_abs_q(self.k_li, x[tr::Q_MITR]);
        let (tric_c, tric_qq) = q_abs_q(self.k_ri, x[tr::Q_TRIC]);
        let (da_c, da_qq) = q_abs_q(self.k_da, x[tr::Q_ADUC]);
        let flows = fo != 0.0;
        let fo_a = if flows {
            fo * (self.ibeta_fo / fo_base)
        } else {
            0.0
        };
        Partials {
            left: ventricle_partials(&self.left, a, x[tr::V_LV], x[tr::p_AA]),
            right: ventricle_partials(&self.right, a, x[tr::V_RV], x[tr::p_PA1]),
            dv_sign: if d_dv < 0.0 { -1.0 } else { 1.0 },
            dv_hs: if dv_s > 0.0 { 0.5 / dv_s } else { 0.0 },
            dv_inv: 1.0 / (self.r_dv + dv_s),
            dv_abs,
            dv_q: y[o::Q_VDUC],
            fo_base,
            fo_a,
            fo_dp: if flows && fo_diff > 0.0 {
                fo_a * self.ik_fo
            } else {
                0.0
            },
            mitr_il: if x[tr::Q_MITR] <= 0.0 && p_la < y[o::P_LV] {
                0.0
            } else {
                self.il_li
            },
            mitr_c,
            mitr_qq,
            tric_il: if x[tr::Q_TRIC] <= 0.0 && y[o::P_RA] < y[o::P_RV] {
                0.0
            } else {
                self.il_ri
            },
            tric_c,
            tric_qq,
            da_c,
            da_qq,
            mitr_pass: x1[tr::Q_MITR] > 0.0,
            tric_pass: x1[tr::Q_TRIC] > 0.0,
        }
    }

    /// The factor of a flow into the increment of state `s`: dt/C of a compartment, dt for
    /// the heart's volumes.
    #[inline(always)]
    fn flow_factor(&self, s: usize) -> f64 {
        match s {
            tr::V_LV | tr::V_LA | tr::V_RV | tr::V_RA => self.dt,
            _ => self.ic_of(s),
        }
    }

    /// dt/C of the compartment whose pressure is state `s`.
    #[inline(always)]
    fn ic_of(&self, s: usize) -> f64 {
        match s {
            tr::p_AO1 => self.ic_ao1,
            tr::p_AO2 => self.ic_ao2,
            tr::p_AO3 => self.ic_ao3,
            tr::p_AO4 => self.ic_ao4,
            tr::p_PA2 => self.ic_pa2,
            tr::p_LUNG => self.ic_lung,
            tr::p_BR => self.ic_br,
            tr::p_SVC => self.ic_svc,
            tr::p_UB => self.ic_ub,
            tr::p_IVC => self.ic_ivc,
            tr::p_HE => self.ic_he,
            tr::p_INTE => self.ic_inte,
            tr::p_VRE => self.ic_vre,
            tr::p_PLAC => self.ic_plac,
            tr::p_LEG => self.ic_leg,
            tr::p_UV => self.ic_uv,
            tr::p_CA => self.ic_ca,
            tr::p_AA => self.ic_aa,
            tr::p_PA1 => self.ic_pa1,
            _ => unreachable!("state {s} is not a compartment's pressure"),
        }
    }

    /// The state part of one Euler step for one vector of tangents: from the state's
    /// tangents before the step `t` (state-major, [`LaneVec::WIDTH`] lanes per state),
    /// `next` gets `t + ∂(dt·f)/∂x · t`, before the parameters' parts
    /// ([`Self::add_param_part`]) and the valve clamps ([`Self::clamp_tangents`]); `ty`,
    /// when asked for, gets the outputs' tangents at the old state. `lin` is the step's
    /// [`Partials`].
    #[inline(always)]
    pub(super) fn tangent_step<W: LaneVec>(
        &self,
        lin: &Partials,
        t: &[f64],
        next: &mut [f64],
        ty: Option<&mut [f64]>,
    ) {
        let w = W::WIDTH;
        assert_eq!(t.len(), NUM_STATES * w, "the tangents of the 29 states");
        assert_eq!(next.len(), NUM_STATES * w, "the tangents of the 29 states");
        // Each state's tangent is loaded where it is used (mostly as a memory operand) and
        // each new one stored as soon as it is known: an array of all 29 between the two
        // would not fit the registers and be copied through the stack.
        macro_rules! s {
            ($name:ident) => {
                lanes::<W>(t, tr::$name)
            };
        }
        // Heart (A25–A30).
        let p_la = W::splat(self.ic_al) * s!(V_LA);
        let p_ra = W::splat(self.ic_ar) * s!(V_RA);
        let (q_lv, p_lv) = ventricle_tangent(&self.left, &lin.left, s!(V_LV), s!(p_AA));
        let (q_rv, p_rv) = ventricle_tangent(&self.right, &lin.right, s!(V_RV), s!(p_PA1));

        // Vascular links (A1–A22).
        let q_arco = W::splat(self.g_isthm) * (s!(p_AO1) - s!(p_AO2));
        let q_aodt = W::splat(self.g_dtao) * (s!(p_AO2) - s!(p_AO3));
        let q_ao34 = W::splat(self.g_daao) * (s!(p_AO3) - s!(p_AO4));
        let q_pa21 = W::splat(self.g_lung) * (s!(p_PA2) - s!(p_LUNG));
        let q_lung = W::splat(self.g_la) * (s!(p_LUNG) - p_la);
        let q_mca = W::splat(self.g_mca) * (s!(p_CA) - s!(p_BR));
        let q_br = W::splat(self.g_br) * (s!(p_BR) - s!(p_SVC));
        let q_svc = W::splat(self.g_svc) * (s!(p_SVC) - p_ra);
        let q_ao13 = W::splat(self.g_uba) * (s!(p_AO1) - s!(p_UB));
        let q_ub = W::splat(self.g_ubv) * (s!(p_UB) - s!(p_SVC));
        let q_he = W::splat(self.g_hv) * (s!(p_HE) - s!(p_IVC));
        let q_ivc = W::splat(self.g_ivc) * (s!(p_IVC) - p_ra);
        let q_uv1 = W::splat(self.g_ha) * (s!(p_UV) - s!(p_HE));
        let q_ao32 = W::splat(self.g_elg) * (s!(p_AO3) - s!(p_HE));
        let q_ao33 = W::splat(self.g_mea) * (s!(p_AO3) - s!(p_INTE));
        let q_inte = W::splat(self.g_porv) * (s!(p_INTE) - s!(p_HE));
        let q_kid = W::splat(self.g_rea) * (s!(p_AO3) - s!(p_VRE));
        let q_vre = W::splat(self.g_rev) * (s!(p_VRE) - s!(p_IVC));
        let q_aom = W::splat(self.g_ua) * (s!(p_AO4) - s!(p_PLAC));
        let q_plac = W::splat(self.g_plac) * (s!(p_PLAC) - s!(p_UV));
        let q_ao41 = W::splat(self.g_fa) * (s!(p_AO4) - s!(p_LEG));
        let q_leg = W::splat(self.g_fv) * (s!(p_LEG) - s!(p_IVC));

        // A23: q = 2d/(R + √(R² + 4K|d|)).
        let d_dv = s!(p_UV) - s!(p_IVC);
        let den = W::splat(lin.dv_hs) * (W::splat(self.k4_dv) * (W::splat(lin.dv_sign) * d_dv));
        let q_vduc = (W::splat(2.0) * d_dv - W::splat(lin.dv_q) * den) * W::splat(lin.dv_inv);
        // A24: q = (max(p_IVC − p_LA, 0)/K)^(1/β); its tangent is 0 where the flow is.
        let q_fo = W::splat(lin.fo_dp) * (s!(p_IVC) - p_la);

        if let Some(ty) = ty {
            assert_eq!(ty.len(), NUM_OUTPUTS * w, "the tangents of the 30 outputs");
            let outs = [
                q_arco, q_aodt, q_ao34, q_pa21, q_lung, q_mca, q_br, q_svc, q_ao13, q_ub, q_he,
                q_ivc, q_uv1, q_ao32, q_ao33, q_inte, q_kid, q_vre, q_aom, q_plac, q_ao41, q_leg,
                q_vduc, q_fo, p_lv, q_lv, p_la, p_rv, q_rv, p_ra,
            ];
            for (i, v) in outs.into_iter().enumerate() {
                v.store(&mut ty[i * w..(i + 1) * w]);
            }
        }

        // One-way atrioventricular valves (D26, D29): `il` is 0 while a valve is closed.
        let dq_mitr = W::splat(lin.mitr_il) * (p_la - p_lv - W::splat(lin.mitr_c) * s!(Q_MITR));
        let dq_tric = W::splat(lin.tric_il) * (p_ra - p_rv - W::splat(lin.tric_c) * s!(Q_TRIC));

        let q_aa = s!(Q_AA);
        let q_ao12 = s!(Q_AO12);
        let q_apol = s!(Q_APOL);
        let q_aduc = s!(Q_ADUC);
        let q_mitr = s!(Q_MITR);
        let q_tric = s!(Q_TRIC);
        let dt = W::splat(self.dt);
        put(
            next,
            tr::p_AO1,
            s!(p_AO1) + W::splat(self.ic_ao1) * (q_aa - q_arco - q_ao12 - q_ao13),
        ); // D1
        put(
            next,
            tr::Q_AA,
            s!(Q_AA) + W::splat(self.il_aa) * (s!(p_AA) - s!(p_AO1) - W::splat(self.r_aa) * q_aa),
        ); // D2
        put(
            next,
            tr::p_AO2,
            s!(p_AO2) + W::splat(self.ic_ao2) * (q_arco + q_aduc - q_aodt),
        ); // D3
        put(
            next,
            tr::Q_AO12,
            s!(Q_AO12)
                + W::splat(self.il_caro) * (s!(p_AO1) - s!(p_CA) - W::splat(self.r_caro) * q_ao12),
        ); // D4
        put(
            next,
            tr::p_AO3,
            s!(p_AO3) + W::splat(self.ic_ao3) * (q_aodt - q_kid - q_ao32 - q_ao33 - q_ao34),
        ); // D5
        put(
            next,
            tr::p_AO4,
            s!(p_AO4) + W::splat(self.ic_ao4) * (q_ao34 - q_ao41 - q_aom),
        ); // D6
        put(
            next,
            tr::p_PA2,
            s!(p_PA2) + W::splat(self.ic_pa2) * (q_apol - q_pa21 - q_aduc),
        ); // D7
        put(
            next,
            tr::Q_APOL,
            s!(Q_APOL)
                + W::splat(self.il_pa) * (s!(p_PA1) - s!(p_PA2) - W::splat(self.r_pa) * q_apol),
        ); // D8
        put(
            next,
            tr::p_LUNG,
            s!(p_LUNG) + W::splat(self.ic_lung) * (q_pa21 - q_lung),
        ); // D9
        put(
            next,
            tr::Q_ADUC,
            s!(Q_ADUC)
                + W::splat(self.il_da)
                    * (s!(p_PA2)
                        - s!(p_AO2)
                        - W::splat(self.r_da) * q_aduc
                        - W::splat(lin.da_c) * q_aduc),
        ); // D10
        put(
            next,
            tr::p_BR,
            s!(p_BR) + W::splat(self.ic_br) * (q_mca - q_br),
        ); // D11
        put(
            next,
            tr::p_SVC,
            s!(p_SVC) + W::splat(self.ic_svc) * (q_br + q_ub - q_svc),
        ); // D12
        put(
            next,
            tr::p_UB,
            s!(p_UB) + W::splat(self.ic_ub) * (q_ao13 - q_ub),
        ); // D13
        put(
            next,
            tr::p_IVC,
            s!(p_IVC) + W::splat(self.ic_ivc) * (q_he + q_vre + q_leg + q_vduc - q_ivc - q_fo),
        ); // D14
        put(
            next,
            tr::p_HE,
            s!(p_HE) + W::splat(self.ic_he) * (q_uv1 + q_ao32 + q_inte - q_he),
        ); // D15
        put(
            next,
            tr::p_INTE,
            s!(p_INTE) + W::splat(self.ic_inte) * (q_ao33 - q_inte),
        ); // D16
        put(
            next,
            tr::p_VRE,
            s!(p_VRE) + W::splat(self.ic_vre) * (q_kid - q_vre),
        ); // D17
        put(
            next,
            tr::p_PLAC,
            s!(p_PLAC) + W::splat(self.ic_plac) * (q_aom - q_plac),
        ); // D18
        put(
            next,
            tr::p_LEG,
            s!(p_LEG) + W::splat(self.ic_leg) * (q_ao41 - q_leg),
        ); // D19
        put(
            next,
            tr::p_UV,
            s!(p_UV) + W::splat(self.ic_uv) * (q_plac - q_uv1 - q_vduc),
        ); // D20
        put(
            next,
            tr::p_CA,
            s!(p_CA) + W::splat(self.ic_ca) * (q_ao12 - q_mca),
        ); // D21
        put(
            next,
            tr::p_AA,
            s!(p_AA) + W::splat(self.ic_aa) * (q_lv - q_aa),
        ); // D22
        put(
            next,
            tr::p_PA1,
            s!(p_PA1) + W::splat(self.ic_pa1) * (q_rv - q_apol),
        ); // D23
        put(next, tr::V_LV, s!(V_LV) + dt * (q_mitr - q_lv)); // D24
        put(next, tr::V_LA, s!(V_LA) + dt * (q_lung + q_fo - q_mitr)); // D25
        put(next, tr::Q_MITR, s!(Q_MITR) + dq_mitr); // D26
        put(next, tr::V_RV, s!(V_RV) + dt * (q_tric - q_rv)); // D27
        put(next, tr::V_RA, s!(V_RA) + dt * (q_svc + q_ivc - q_tric)); // D28
        put(next, tr::Q_TRIC, s!(Q_TRIC) + dq_tric); // D29
    }

    /// The valve clamps after a step, on the tangents of lanes `t` (state-major, `w` lanes
    /// per state): a flow clamped at 0 has derivative 0.
    #[inline(always)]
    pub(super) fn clamp_tangents(lin: &Partials, t: &mut [f64], w: usize) {
        if !lin.mitr_pass {
            t[tr::Q_MITR * w..(tr::Q_MITR + 1) * w].fill(0.0);
        }
        if !lin.tric_pass {
            t[tr::Q_TRIC * w..(tr::Q_TRIC + 1) * w].fill(0.0);
        }
    }

    /// Parameter `j`'s own part of one step, times `scale` (its seed over its value: 1 for
    /// the derivative along ln p_j), added to lane `l` of the state tangents `t` (before the
    /// clamps) and, when recording, of the output tangents `ty` (both state-major, `w` lanes
    /// per row). `x`, `dx` and `y` are the step's values: state, increments and outputs.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn add_param_part(
        &self,
        j: usize,
        scale: f64,
        l: usize,
        w: usize,
        (x, _, y, a, aa): (&State, &State, &Outputs, f64, f64),
        lin: &Partials,
        t: &mut [f64],
        ty: Option<&mut [f64]>,
    ) {
        let mut part = Part {
            m: self,
            lin,
            l,
            w,
            t,
            ty,
        };
        // Compartments, inertances and links are `ParamKind::Increment`/`Link`
        // ([`Self::add_param_part_of`]); the rest are here.
        match j {
            // Inertances: d = (dt/L)·(Δp − R·Q), ∂/∂ln R = −(dt/L)·R·Q.
            p::R_AA => part.state(tr::Q_AA, -scale * (self.il_aa * (self.r_aa * x[tr::Q_AA]))),
            p::R_CARO => part.state(
                tr::Q_AO12,
                -scale * (self.il_caro * (self.r_caro * x[tr::Q_AO12])),
            ),
            p::R_PA => part.state(
                tr::Q_APOL,
                -scale * (self.il_pa * (self.r_pa * x[tr::Q_APOL])),
            ),
            p::R_DA => part.state(
                tr::Q_ADUC,
                -scale * (self.il_da * (self.r_da * x[tr::Q_ADUC])),
            ),
            p::K_DA => part.state(tr::Q_ADUC, -scale * (self.il_da * (self.k_da * lin.da_qq))),
            // The valves, open: d = (dt/L)·(Δp − K·Q·|Q|).
            p::K_Li => part.state(
                tr::Q_MITR,
                -scale * (lin.mitr_il * (self.k_li * lin.mitr_qq)),
            ),
            p::K_Ri => part.state(
                tr::Q_TRIC,
                -scale * (lin.tric_il * (self.k_ri * lin.tric_qq)),
            ),
            // Atria: p = U·aa + V/C.
            p::U_aLO => part.left_atrium(scale * (self.u_alo * aa)),
            p::C_aL => part.left_atrium(-scale * (self.ic_al * x[tr::V_LA])),
            p::U_aRO => part.right_atrium(scale * (self.u_aro * aa)),
            p::C_aR => part.right_atrium(-scale * (self.ic_ar * x[tr::V_RA])),
            // Ductus venosus: R in R and R², K in 4K|d|.
            p::R_DV => part.ductus_venosus(scale * (2.0 * self.r_dv2), scale * self.r_dv),
            p::K_DV => part.ductus_venosus(scale * (self.k4_dv * lin.dv_abs), 0.0),
            // Foramen ovale, flowing: q = (m/K)^(1/β).
            p::K_FO => part.flow(Flow::Fo, lin.fo_a * (-scale * lin.fo_base)),
            p::beta_FO => {
                // ∂q/∂(1/β) = q·ln(base), 0 where the flow is.
                let fo = y[o::Q_FO];
                let b = if fo != 0.0 {
                    fo * crate::model::fastmath::ln_pos(lin.fo_base)
                } else {
                    0.0
                };
                part.flow(Flow::Fo, -scale * (b * self.ibeta_fo));
            }
            _ => {
                debug_assert!(
                    matches!(self.param_kind(j), ParamKind::Other(_)),
                    "parameter {j} has a ParamKind of its own"
                );
                part.ventricle(j, scale, x, a);
            }
        }
    }
}

/// How a parameter's part of a step is added ([`Model::param_kind`]): the two commonest
/// shapes resolved once per pass, the rest by [`Model::add_param_part`].
#[derive(Debug, Clone, Copy)]
pub(super) enum ParamKind {
    /// A compartment's compliance or an inertance (L_Li, L_Ri included): −(its increment) on
    /// its own state.
    Increment(usize),
    /// A link's resistance: −q into the increments of the states it joins, with their
    /// factors.
    Link {
        out: usize,
        into: usize,
        fi: f64,
        from: usize,
        ff: f64,
    },
    Other(usize),
}

impl Model<f64> {
    /// Parameter `j`'s [`ParamKind`].
    pub(super) fn param_kind(&self, j: usize) -> ParamKind {
        if let Some(s) = COMPARTMENT_OF[j] {
            return ParamKind::Increment(s);
        }
        match j {
            p::L_AA => ParamKind::Increment(tr::Q_AA),
            p::L_CARO => ParamKind::Increment(tr::Q_AO12),
            p::L_PA => ParamKind::Increment(tr::Q_APOL),
            p::L_DA => ParamKind::Increment(tr::Q_ADUC),
            p::L_Li => ParamKind::Increment(tr::Q_MITR),
            p::L_Ri => ParamKind::Increment(tr::Q_TRIC),
            _ => match LINK_OF[j] {
                Some(k) => {
                    let link = &LINKS[k];
                    ParamKind::Link {
                        out: link.out,
                        into: link.into,
                        fi: self.flow_factor(link.into),
                        from: link.from,
                        ff: self.flow_factor(link.from),
                    }
                }
                None => ParamKind::Other(j),
            },
        }
    }

    /// [`Self::add_param_part`] by the parameter's [`ParamKind`]: the same operations.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn add_param_part_of(
        &self,
        kind: ParamKind,
        scale: f64,
        l: usize,
        w: usize,
        values: (&State, &State, &Outputs, f64, f64),
        lin: &Partials,
        t: &mut [f64],
        ty: Option<&mut [f64]>,
    ) {
        let (_, dx, y, _, _) = values;
        match kind {
            ParamKind::Increment(s) => t[s * w + l] += -scale * dx[s],
            ParamKind::Link {
                out,
                into,
                fi,
                from,
                ff,
            } => {
                let v = -scale * y[out];
                t[into * w + l] += fi * v;
                t[from * w + l] += -(ff * v);
                if let Some(ty) = ty {
                    ty[out * w + l] += v;
                }
            }
            ParamKind::Other(j) => self.add_param_part(j, scale, l, w, values, lin, t, ty),
        }
    }
}

/// A pass's parameters' parts ([`Model::add_param_part_of`]) on the steps that record
/// nothing, resolved once per pass by their shape over the whole buffer of state tangents
/// (vector-major, then state-major, `w` lanes per state): the compartments' and inertances'
/// and the links' as flat lists of index updates with no branch per parameter, the rest
/// through [`Model::add_param_part`]. The same operations as [`Model::add_param_part_of`] on the
/// same entries (each lane's part touches only its own lane, so the order among the
/// parameters does not matter).
#[derive(Debug, Clone, Default)]
pub(super) struct PassParts {
    /// (index of the entry, its state, seed over value): −(its increment).
    increments: Vec<(usize, usize, f64)>,
    /// A link's −q into the entries of the two states it joins.
    links: Vec<LinkPart>,
    /// (vector, lane, parameter, seed over value).
    other: Vec<(usize, usize, usize, f64)>,
}

#[derive(Debug, Clone, Copy)]
struct LinkPart {
    /// The link's output.
    out: usize,
    /// The indices of the entries of the states it joins, with their factors.
    into: usize,
    fi: f64,
    from: usize,
    ff: f64,
    scale: f64,
}

impl PassParts {
    /// The parts of `chunks` (a vector of `w` lanes each: a parameter's kind and its seed
    /// over its value, a lane each).
    pub(super) fn new(chunks: &[Vec<(ParamKind, f64)>], w: usize) -> Self {
        let mut parts = Self::default();
        for (c, chunk) in chunks.iter().enumerate() {
            let at = |s: usize, l: usize| (c * NUM_STATES + s) * w + l;
            for (l, &(kind, scale)) in chunk.iter().enumerate() {
                match kind {
                    ParamKind::Increment(s) => parts.increments.push((at(s, l), s, scale)),
                    ParamKind::Link {
                        out,
                        into,
                        fi,
                        from,
                        ff,
                    } => parts.links.push(LinkPart {
                        out,
                        into: at(into, l),
                        fi,
                        from: at(from, l),
                        ff,
                        scale,
                    }),
                    ParamKind::Other(j) => parts.other.push((c, l, j, scale)),
                }
            }
        }
        parts
    }
}

impl Model<f64> {
    /// Every parameter's own part of one step ([`PassParts`], built for vectors of `w`
    /// lanes) added to the state tangents `t` (the whole buffer, before the clamps).
    #[inline(always)]
    pub(super) fn add_pass_parts(
        &self,
        parts: &PassParts,
        w: usize,
        values: (&State, &State, &Outputs, f64, f64),
        lin: &Partials,
        t: &mut [f64],
    ) {
        let (_, dx, y, _, _) = values;
        for &(i, s, scale) in &parts.increments {
            t[i] += -scale * dx[s];
        }
        for k in &parts.links {
            let v = -k.scale * y[k.out];
            t[k.into] += k.fi * v;
            t[k.from] += -(k.ff * v);
        }
        let per = NUM_STATES * w;
        for &(c, l, j, scale) in &parts.other {
            let t1 = &mut t[c * per..(c + 1) * per];
            self.add_param_part(j, scale, l, w, values, lin, t1, None);
        }
    }
}

/// A flow whose tangent feeds the increments: one of the 22 links, the ductus venosus, the
/// foramen ovale, or a ventricle's outflow.
#[derive(Clone, Copy)]
enum Flow {
    Link(usize),
    Dv,
    Fo,
    Lv,
    Rv,
}

/// A vascular link: its resistance, its output, the increments it enters with their signs.
struct Link {
    param: usize,
    out: usize,
    /// (state whose increment takes +q, state whose increment takes −q).
    into: usize,
    from: usize,
}

const fn link(param: usize, out: usize, from: usize, into: usize) -> Link {
    Link {
        param,
        out,
        into,
        from,
    }
}

/// The links A1–A22 in the kernel's order: a flow from the compartment `from` into `into`
/// (the heart's volumes take the flows into the atria and out of the ventricles).
const LINKS: [Link; 22] = [
    link(p::R_ISTHM, o::Q_ARCO, tr::p_AO1, tr::p_AO2),
    link(p::R_DTAO, o::Q_AODT, tr::p_AO2, tr::p_AO3),
    link(p::R_DAAO, o::Q_AO34, tr::p_AO3, tr::p_AO4),
    link(p::R_LUNG, o::Q_PA21, tr::p_PA2, tr::p_LUNG),
    link(p::R_LA, o::Q_LUNG, tr::p_LUNG, tr::V_LA),
    link(p::R_MCA, o::Q_MCA, tr::p_CA, tr::p_BR),
    link(p::R_BR, o::Q_BR, tr::p_BR, tr::p_SVC),
    link(p::R_SVC, o::Q_SVC, tr::p_SVC, tr::V_RA),
    link(p::R_UBA, o::Q_AO13, tr::p_AO1, tr::p_UB),
    link(p::R_UBV, o::Q_UB, tr::p_UB, tr::p_SVC),
    link(p::R_HV, o::Q_HE, tr::p_HE, tr::p_IVC),
    link(p::R_IVC, o::Q_IVC, tr::p_IVC, tr::V_RA),
    link(p::R_HA, o::Q_UV1, tr::p_UV, tr::p_HE),
    link(p::R_ELG, o::Q_AO32, tr::p_AO3, tr::p_HE),
    link(p::R_MEA, o::Q_AO33, tr::p_AO3, tr::p_INTE),
    link(p::R_PORV, o::Q_INTE, tr::p_INTE, tr::p_HE),
    link(p::R_REA, o::Q_KID, tr::p_AO3, tr::p_VRE),
    link(p::R_REV, o::Q_VRE, tr::p_VRE, tr::p_IVC),
    link(p::R_UA, o::Q_AOM, tr::p_AO4, tr::p_PLAC),
    link(p::R_PLAC, o::Q_PLAC, tr::p_PLAC, tr::p_UV),
    link(p::R_FA, o::Q_AO41, tr::p_AO4, tr::p_LEG),
    link(p::R_FV, o::Q_LEG, tr::p_LEG, tr::p_IVC),
];

/// The state of each parameter that is a compartment's compliance.
const COMPARTMENT_OF: [Option<usize>; NUM_PARAMS] = {
    let mut of = [None; NUM_PARAMS];
    let mut k = 0;
    while k < super::COMPARTMENTS.len() {
        let (s, c) = super::COMPARTMENTS[k];
        of[c] = Some(s);
        k += 1;
    }
    of
};

/// The link of each parameter that is a link's resistance.
const LINK_OF: [Option<usize>; NUM_PARAMS] = {
    let mut of = [None; NUM_PARAMS];
    let mut k = 0;
    while k < LINKS.len() {
        of[LINKS[k].param] = Some(k);
        k += 1;
    }
    of
};

/// One parameter's part of a step, being added to its lane.
struct Part<'a> {
    m: &'a Model<f64>,
    lin: &'a Partials,
    l: usize,
    w: usize,
    t: &'a mut [f64],
    ty: Option<&'a mut [f64]>,
}

impl Part<'_> {
    #[inline(always)]
    fn state(&mut self, s: usize, v: f64) {
        let i = s * self.w + self.l;
        self.t[i] += v;
    }

    #[inline(always)]
    fn output(&mut self, o: usize, v: f64) {
        if let Some(ty) = self.ty.as_deref_mut() {
            let i = o * self.w + self.l;
            ty[i] += v;
        }
    }

    /// A flow's tangent `v`, into the increments it enters and its output.
    #[inline(always)]
    fn flow(&mut self, f: Flow, v: f64) {
        let (out, into, from) = match f {
            Flow::Link(k) => (LINKS[k].out, LINKS[k].into, LINKS[k].from),
            Flow::Dv => (o::Q_VDUC, tr::p_IVC, tr::p_UV),
            Flow::Fo => (o::Q_FO, tr::V_LA, tr::p_IVC),
            Flow::Lv => (o::Q_LV, tr::p_AA, tr::V_LV),
            Flow::Rv => (o::Q_RV, tr::p_PA1, tr::V_RV),
        };
        let (fi, ff) = (self.m.flow_factor(into), self.m.flow_factor(from));
        self.state(into, fi * v);
        self.state(from, -(ff * v));
        self.output(out, v);
    }

    /// The left atrium's pressure tangent `v`: into the lung's outflow, the foramen ovale
    /// and the mitral valve.
    #[inline(always)]
    fn left_atrium(&mut self, v: f64) {
        let (m, lin) = (self.m, self.lin);
        self.output(o::P_LA, v);
        self.flow(Flow::Link(4), -(m.g_la * v));
        self.flow(Flow::Fo, -(lin.fo_dp * v));
        self.state(tr::Q_MITR, lin.mitr_il * v);
    }

    /// The right atrium's pressure tangent `v`: into the caval flows and the tricuspid valve.
    #[inline(always)]
    fn right_atrium(&mut self, v: f64) {
        let m = self.m;
        self.output(o::P_RA, v);
        self.flow(Flow::Link(7), -(m.g_svc * v));
        self.flow(Flow::Link(11), -(m.g_ivc * v));
        self.state(tr::Q_TRIC, self.lin.tric_il * v);
    }

    /// The ductus venosus's flow for tangents `arg` of R² + 4K|d| and `r` of R.
    #[inline(always)]
    fn ductus_venosus(&mut self, arg: f64, r: f64) {
        let lin = self.lin;
        let den = lin.dv_hs * arg + r;
        self.flow(Flow::Dv, -(lin.dv_q * den) * lin.dv_inv);
    }

    /// A ventricle's parameter (U_0, E_dia, E_sys, R_v or K of either side).
    #[inline(always)]
    fn ventricle(&mut self, j: usize, scale: f64, x: &State, a: f64) {
        let m = self.m;
        let (left, v, lp, vol, flow, p_out, valve_il, valve_row) =
            if [p::U_LO, p::E_diaL, p::E_sysL, p::R_vL, p::K_LO].contains(&j) {
                (
                    true,
                    &m.left,
                    &self.lin.left,
                    x[tr::V_LV],
                    Flow::Lv,
                    o::P_LV,
                    self.lin.mitr_il,
                    tr::Q_MITR,
                )
            } else {
                (
                    false,
                    &m.right,
                    &self.lin.right,
                    x[tr::V_RV],
                    Flow::Rv,
                    o::P_RV,
                    self.lin.tric_il,
                    tr::Q_TRIC,
                )
            };
        let [u0, e_dia, e_sys, rv, k] = if left {
            [p::U_LO, p::E_diaL, p::E_sysL, p::R_vL, p::K_LO]
        } else {
            [p::U_RO, p::E_diaR, p::E_sysR, p::R_vR, p::K_RO]
        };
        // Tangents of P* = U_0·a + (E_dia + E_sys·a)·V, of R_v² + K·d, of R_v, and of the
        // pressure's −R_v·Q.
        let (ps, arg, r, pv) = match j {
            _ if j == u0 => (scale * (v.u0 * a), 0.0, 0.0, 0.0),
            _ if j == e_dia => (scale * (v.e_dia * vol), 0.0, 0.0, 0.0),
            _ if j == e_sys => (scale * (v.e_sys * a * vol), 0.0, 0.0, 0.0),
            _ if j == rv => (
                0.0,
                scale * (2.0 * v.rv2),
                scale * v.rv,
                -(scale * (lp.q * v.rv)),
            ),
            _ => {
                debug_assert_eq!(j, k);
                (0.0, scale * (v.k * lp.d), 0.0, 0.0)
            }
        };
        let d = if lp.open { ps } else { 0.0 };
        let den = lp.hs * (v.k * d + arg) + r;
        let q = (d - lp.q * den) * lp.inv;
        let p = ps - v.rv * q + pv;
        self.flow(flow, q);
        self.output(p_out, p);
        self.state(valve_row, -(valve_il * p));
    }
}

/// The `W::WIDTH` lanes of row `i` of `t` (state-major).
#[inline(always)]
fn lanes<W: LaneVec>(t: &[f64], i: usize) -> W {
    W::load(&t[i * W::WIDTH..(i + 1) * W::WIDTH])
}

/// Stores `v` as row `i` of `t` (state-major).
#[inline(always)]
fn put<W: LaneVec>(t: &mut [f64], i: usize, v: W) {
    v.store(&mut t[i * W::WIDTH..(i + 1) * W::WIDTH]);
}

/// A ventricle's outflow and pressure tangents (A25–A26 or A28–A29) along the state.
#[inline(always)]
fn ventricle_tangent<W: LaneVec>(
    v: &Ventricle<f64>,
    l: &VentriclePartials,
    t_vol: W,
    t_art: W,
) -> (W, W) {
    let ps = W::splat(l.e) * t_vol;
    let d = W::splat(l.open_f) * (ps - t_art);
    let den = W::splat(l.hs) * (W::splat(v.k) * d);
    let q = (d - W::splat(l.q) * den) * W::splat(l.inv);
    let pv = ps - W::splat(v.rv) * q;
    (q, pv)
}

/// A ventricle's [`VentriclePartials`] at activation `a`, volume `vol` and arterial
/// pressure `p_art`.
#[inline(always)]
fn ventricle_partials(
    v: &super::Ventricle<f64>,
    a: f64,
    vol: f64,
    p_art: f64,
) -> VentriclePartials {
    let e = v.e_dia + v.e_sys * a;
    let p_star = v.u0 * a + e * vol;
    let diff = p_star - p_art;
    let open = diff > 0.0;
    let d = if open { diff } else { 0.0 };
    let s = (v.rv2 + v.k * d).sqrt();
    let den = v.rv + s;
    VentriclePartials {
        e,
        open,
        open_f: if open { 1.0 } else { 0.0 },
        d,
        hs: if s > 0.0 { 0.5 / s } else { 0.0 },
        inv: 1.0 / den,
        q: d / den,
    }
}

/// Most entries per row of the step's matrix ([`StepMatrix`]).
const ROW: usize = 7;

/// The state part of a step as a matrix, `I + ∂(dt·f)/∂x`, on the fixed sparsity of the
/// circulation (107 entries): row `i` holds the coefficients of the states its increment
/// reads, in the order [`Model::matrix_step`] reads them. Most rows are constant (the
/// vascular links' and compartments' coefficients), written once ([`Model::constant_rows`]);
/// the heart's, the valves', the ductus venosus's and the foramen ovale's follow the step's
/// values ([`Model::varying_rows`]).
#[derive(Debug, Clone)]
pub(super) struct StepMatrix {
    a: [[f64; ROW]; NUM_STATES],
}

impl StepMatrix {
    pub(super) fn new(m: &Model<f64>) -> Self {
        let mut s = Self {
            a: [[0.0; ROW]; NUM_STATES],
        };
        m.constant_rows(&mut s);
        s
    }
}

/// The row of a compartment between two links, (dt/C)·(q_in − q_out) with q_in = g_in·(p_in −
/// p) and q_out = g_out·(p − p_out): the coefficients of (p_in, p, p_out).
fn between(c: f64, g_in: f64, g_out: f64) -> [f64; 3] {
    [c * g_in, 1.0 - c * (g_in + g_out), c * g_out]
}

/// A ventricle's outflow and pressure along its volume's and arterial pressure's tangents:
/// `(∂q/∂V, ∂q/∂p_art, ∂p/∂V, ∂p/∂p_art)`, the step's [`ventricle_tangent`] as numbers.
#[inline(always)]
fn ventricle_rows(v: &Ventricle<f64>, l: &VentriclePartials) -> (f64, f64, f64, f64) {
    let c = l.inv * (1.0 - l.q * (l.hs * v.k)) * l.open_f;
    let (qv, qa) = (c * l.e, -c);
    (qv, qa, l.e - v.rv * qv, -(v.rv * qa))
}

impl Model<f64> {
    /// The rows of [`StepMatrix`] that do not change from step to step.
    fn constant_rows(&self, m: &mut StepMatrix) {
        let a = &mut m.a;
        let dt = self.dt;
        // D1: (dt/C)·(Q_AA − q_arco − Q_AO12 − q_ao13).
        let c = self.ic_ao1;
        a[tr::p_AO1][..5].copy_from_slice(&[
            c,
            1.0 - c * (self.g_isthm + self.g_uba),
            c * self.g_isthm,
            -c,
            c * self.g_uba,
        ]);
        // D2: (dt/L)·(p_AA − p_AO1 − R·Q_AA).
        let l = self.il_aa;
        a[tr::Q_AA][..3].copy_from_slice(&[l, -l, 1.0 - l * self.r_aa]);
        // D3: (dt/C)·(q_arco + Q_ADUC − q_aodt).
        let c = self.ic_ao2;
        a[tr::p_AO2][..4].copy_from_slice(&[
            c * self.g_isthm,
            1.0 - c * (self.g_isthm + self.g_dtao),
            c * self.g_dtao,
            c,
        ]);
        // D4.
        let l = self.il_caro;
        a[tr::Q_AO12][..3].copy_from_slice(&[l, -l, 1.0 - l * self.r_caro]);
        // D5: (dt/C)·(q_aodt − q_kid − q_ao32 − q_ao33 − q_ao34).
        let c = self.ic_ao3;
        a[tr::p_AO3][..6].copy_from_slice(&[
            c * self.g_dtao,
            1.0 - c * (self.g_dtao + self.g_rea + self.g_elg + self.g_mea + self.g_daao),
            c * self.g_rea,
            c * self.g_elg,
            c * self.g_mea,
            c * self.g_daao,
        ]);
        // D6: (dt/C)·(q_ao34 − q_ao41 − q_aom).
        let c = self.ic_ao4;
        a[tr::p_AO4][..4].copy_from_slice(&[
            c * self.g_daao,
            1.0 - c * (self.g_daao + self.g_fa + self.g_ua),
            c * self.g_fa,
            c * self.g_ua,
        ]);
        // D7: (dt/C)·(Q_APOL − q_pa21 − Q_ADUC).
        let c = self.ic_pa2;
        a[tr::p_PA2][..4].copy_from_slice(&[c, 1.0 - c * self.g_lung, c * self.g_lung, -c]);
        // D8.
        let l = self.il_pa;
        a[tr::Q_APOL][..3].copy_from_slice(&[l, -l, 1.0 - l * self.r_pa]);
        // D9: (dt/C)·(q_pa21 − q_lung), q_lung = g·(p_LUNG − V_LA/C_aL − U·aa).
        let c = self.ic_lung;
        a[tr::p_LUNG][..3].copy_from_slice(&[
            c * self.g_lung,
            1.0 - c * (self.g_lung + self.g_la),
            c * (self.g_la * self.ic_al),
        ]);
        // D11: (dt/C)·(q_mca − q_br).
        a[tr::p_BR][..3].copy_from_slice(&between(self.ic_br, self.g_mca, self.g_br));
        // D12: (dt/C)·(q_br + q_ub − q_svc).
        let c = self.ic_svc;
        a[tr::p_SVC][..4].copy_from_slice(&[
            c * self.g_br,
            c * self.g_ubv,
            1.0 - c * (self.g_br + self.g_ubv + self.g_svc),
            c * (self.g_svc * self.ic_ar),
        ]);
        // D13: (dt/C)·(q_ao13 − q_ub).
        a[tr::p_UB][..3].copy_from_slice(&between(self.ic_ub, self.g_uba, self.g_ubv));
        // D15: (dt/C)·(q_uv1 + q_ao32 + q_inte − q_he).
        let c = self.ic_he;
        a[tr::p_HE][..5].copy_from_slice(&[
            c * self.g_ha,
            c * self.g_elg,
            c * self.g_porv,
            1.0 - c * (self.g_ha + self.g_elg + self.g_porv + self.g_hv),
            c * self.g_hv,
        ]);
        // D16: (dt/C)·(q_ao33 − q_inte).
        a[tr::p_INTE][..3].copy_from_slice(&between(self.ic_inte, self.g_mea, self.g_porv));
        // D17: (dt/C)·(q_kid − q_vre).
        a[tr::p_VRE][..3].copy_from_slice(&between(self.ic_vre, self.g_rea, self.g_rev));
        // D18: (dt/C)·(q_aom − q_plac).
        a[tr::p_PLAC][..3].copy_from_slice(&between(self.ic_plac, self.g_ua, self.g_plac));
        // D19: (dt/C)·(q_ao41 − q_leg).
        a[tr::p_LEG][..3].copy_from_slice(&between(self.ic_leg, self.g_fa, self.g_fv));
        // D21: (dt/C)·(Q_AO12 − q_mca).
        let c = self.ic_ca;
        a[tr::p_CA][..3].copy_from_slice(&[c, 1.0 - c * self.g_mca, c * self.g_mca]);
        // D28: dt·(q_svc + q_ivc − Q_TRIC).
        a[tr::V_RA][..4].copy_from_slice(&[
            dt * self.g_svc,
            dt * self.g_ivc,
            1.0 - dt * ((self.g_svc + self.g_ivc) * self.ic_ar),
            -dt,
        ]);
    }

    /// The rows of [`StepMatrix`] that follow the step's values `lin`.
    #[inline(always)]
    pub(super) fn varying_rows(&self, lin: &Partials, m: &mut StepMatrix) {
        let a = &mut m.a;
        let dt = self.dt;
        let (lqv, lqa, lpv, lpa) = ventricle_rows(&self.left, &lin.left);
        let (rqv, rqa, rpv, rpa) = ventricle_rows(&self.right, &lin.right);
        // The ductus venosus: q = γ·(p_UV − p_IVC).
        let g = (2.0 - lin.dv_q * (lin.dv_hs * (self.k4_dv * lin.dv_sign))) * lin.dv_inv;
        let fo = lin.fo_dp;
        // D10: (dt/L)·(p_PA2 − p_AO2 − R·Q − K·Q·|Q|).
        let l = self.il_da;
        a[tr::Q_ADUC][..3].copy_from_slice(&[l, -l, 1.0 - l * (self.r_da + lin.da_c)]);
        // D14: (dt/C)·(q_he + q_vre + q_leg + q_vduc − q_ivc − q_fo).
        let c = self.ic_ivc;
        a[tr::p_IVC] = [
            c * self.g_hv,
            c * self.g_rev,
            c * self.g_fv,
            c * g,
            1.0 - c * (self.g_hv + self.g_rev + self.g_fv + g + self.g_ivc + fo),
            c * (self.g_ivc * self.ic_ar),
            c * (fo * self.ic_al),
        ];
        // D20: (dt/C)·(q_plac − q_uv1 − q_vduc).
        let c = self.ic_uv;
        a[tr::p_UV][..4].copy_from_slice(&[
            c * self.g_plac,
            1.0 - c * (self.g_plac + self.g_ha + g),
            c * self.g_ha,
            c * g,
        ]);
        // D22, D23: (dt/C)·(q_V − Q_out).
        let c = self.ic_aa;
        a[tr::p_AA][..3].copy_from_slice(&[c * lqv, 1.0 + c * lqa, -c]);
        let c = self.ic_pa1;
        a[tr::p_PA1][..3].copy_from_slice(&[c * rqv, 1.0 + c * rqa, -c]);
        // D24, D27: dt·(Q_valve − q_V).
        a[tr::V_LV][..3].copy_from_slice(&[dt, 1.0 - dt * lqv, -(dt * lqa)]);
        a[tr::V_RV][..3].copy_from_slice(&[dt, 1.0 - dt * rqv, -(dt * rqa)]);
        // D25: dt·(q_lung + q_fo − Q_MITR).
        a[tr::V_LA][..4].copy_from_slice(&[
            dt * self.g_la,
            1.0 - dt * ((self.g_la + fo) * self.ic_al),
            dt * fo,
            -dt,
        ]);
        // D26, D29: (dt/L)·(p_atrium − p_V − K·Q·|Q|), 0 while closed.
        let l = lin.mitr_il;
        a[tr::Q_MITR][..4].copy_from_slice(&[
            l * self.ic_al,
            -(l * lpv),
            -(l * lpa),
            1.0 - l * lin.mitr_c,
        ]);
        let l = lin.tric_il;
        a[tr::Q_TRIC][..4].copy_from_slice(&[
            l * self.ic_ar,
            -(l * rpv),
            -(l * rpa),
            1.0 - l * lin.tric_c,
        ]);
    }

    /// The state part of one Euler step as [`StepMatrix`] `m` times `G` vectors of tangents:
    /// from `t` (vector-major, then state-major, [`LaneVec::WIDTH`] lanes per state), `next`
    /// gets `m·t`, before the parameters' parts and the clamps. The same derivative as
    /// [`Self::tangent_step`] without its outputs, in fewer operations and no intermediate
    /// values: each row reads its states straight from memory, and each of its coefficients
    /// is broadcast once for the `G` vectors. Every lane does the same operations in the same
    /// order whatever `G` is.
    #[inline(always)]
    pub(super) fn matrix_step<W: LaneVec, const G: usize>(
        m: &StepMatrix,
        t: &[f64],
        next: &mut [f64],
    ) {
        let per = NUM_STATES * W::WIDTH;
        assert_eq!(t.len(), G * per, "the tangents of the 29 states");
        assert_eq!(next.len(), G * per, "the tangents of the 29 states");
        // Row `r` of `m` times the states listed, in its order (see the rows' builders).
        macro_rules! row {
            ($r:ident: $c0:ident $(, $c:ident)*) => {{
                let a = &m.a[tr::$r];
                for g in 0..G {
                    let t = &t[g * per..(g + 1) * per];
                    let mut acc = W::splat(a[0]) * lanes::<W>(t, tr::$c0);
                    let mut _k = 1;
                    $(
                        acc = acc + W::splat(a[_k]) * lanes::<W>(t, tr::$c);
                        _k += 1;
                    )*
                    put(&mut next[g * per..(g + 1) * per], tr::$r, acc);
                }
            }};
        }
        row!(p_AO1: Q_AA, p_AO1, p_AO2, Q_AO12, p_UB);
        row!(Q_AA: p_AA, p_AO1, Q_AA);
        row!(p_AO2: p_AO1, p_AO2, p_AO3, Q_ADUC);
        row!(Q_AO12: p_AO1, p_CA, Q_AO12);
        row!(p_AO3: p_AO2, p_AO3, p_VRE, p_HE, p_INTE, p_AO4);
        row!(p_AO4: p_AO3, p_AO4, p_LEG, p_PLAC);
        row!(p_PA2: Q_APOL, p_PA2, p_LUNG, Q_ADUC);
        row!(Q_APOL: p_PA1, p_PA2, Q_APOL);
        row!(p_LUNG: p_PA2, p_LUNG, V_LA);
        row!(Q_ADUC: p_PA2, p_AO2, Q_ADUC);
        row!(p_BR: p_CA, p_BR, p_SVC);
        row!(p_SVC: p_BR, p_UB, p_SVC, V_RA);
        row!(p_UB: p_AO1, p_UB, p_SVC);
        row!(p_IVC: p_HE, p_VRE, p_LEG, p_UV, p_IVC, V_RA, V_LA);
        row!(p_HE: p_UV, p_AO3, p_INTE, p_HE, p_IVC);
        row!(p_INTE: p_AO3, p_INTE, p_HE);
        row!(p_VRE: p_AO3, p_VRE, p_IVC);
        row!(p_PLAC: p_AO4, p_PLAC, p_UV);
        row!(p_LEG: p_AO4, p_LEG, p_IVC);
        row!(p_UV: p_PLAC, p_UV, p_HE, p_IVC);
        row!(p_CA: Q_AO12, p_CA, p_BR);
        row!(p_AA: V_LV, p_AA, Q_AA);
        row!(p_PA1: V_RV, p_PA1, Q_APOL);
        row!(V_LV: Q_MITR, V_LV, p_AA);
        row!(V_LA: p_LUNG, V_LA, p_IVC, Q_MITR);
        row!(Q_MITR: V_LA, V_LV, p_AA, Q_MITR);
        row!(V_RV: Q_TRIC, V_RV, p_PA1);
        row!(V_RA: p_SVC, p_IVC, V_RA, Q_TRIC);
        row!(Q_TRIC: V_RA, V_RV, p_PA1, Q_TRIC);
    }
}

/// Indices of the outputs A1–A30 in `y` (their tracing index minus the 29 states).
mod o {
    use crate::model::tracings::{NUM_STATES, tr};
    pub const Q_ARCO: usize = tr::Q_ARCO - NUM_STATES;
    pub const Q_AODT: usize = tr::Q_AODT - NUM_STATES;
    pub const Q_AO34: usize = tr::Q_AO34 - NUM_STATES;
    pub const Q_PA21: usize = tr::Q_PA21 - NUM_STATES;
    pub const Q_LUNG: usize = tr::Q_LUNG - NUM_STATES;
    pub const Q_MCA: usize = tr::Q_MCA - NUM_STATES;
    pub const Q_BR: usize = tr::Q_BR - NUM_STATES;
    pub const Q_SVC: usize = tr::Q_SVC - NUM_STATES;
    pub const Q_AO13: usize = tr::Q_AO13 - NUM_STATES;
    pub const Q_UB: usize = tr::Q_UB - NUM_STATES;
    pub const Q_HE: usize = tr::Q_HE - NUM_STATES;
    pub const Q_IVC: usize = tr::Q_IVC - NUM_STATES;
    pub const Q_UV1: usize = tr::Q_UV1 - NUM_STATES;
    pub const Q_AO32: usize = tr::Q_AO32 - NUM_STATES;
    pub const Q_AO33: usize = tr::Q_AO33 - NUM_STATES;
    pub const Q_INTE: usize = tr::Q_INTE - NUM_STATES;
    pub const Q_KID: usize = tr::Q_KID - NUM_STATES;
    pub const Q_VRE: usize = tr::Q_VRE - NUM_STATES;
    pub const Q_AOM: usize = tr::Q_AOM - NUM_STATES;
    pub const Q_PLAC: usize = tr::Q_PLAC - NUM_STATES;
    pub const Q_AO41: usize = tr::Q_AO41 - NUM_STATES;
    pub const Q_LEG: usize = tr::Q_LEG - NUM_STATES;
    pub const Q_VDUC: usize = tr::Q_VDUC - NUM_STATES;
    pub const Q_FO: usize = tr::Q_FO - NUM_STATES;
    pub const P_LV: usize = tr::p_LV - NUM_STATES;
    pub const Q_LV: usize = tr::Q_LV - NUM_STATES;
    pub const P_LA: usize = tr::p_LA - NUM_STATES;
    pub const P_RV: usize = tr::p_RV - NUM_STATES;
    pub const Q_RV: usize = tr::Q_RV - NUM_STATES;
    pub const P_RA: usize = tr::p_RA - NUM_STATES;
}
