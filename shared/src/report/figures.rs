//! The study figures, as SVG (plotters): fitted against target tracings (the paper's Fig. 3),
//! spread against error (Fig. 4), per-parameter errors by method (Figs. 5–6) and the
//! one-at-a-time PI sensitivity heatmap (Fig. 7).

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::model::tracings::{SeriesStats, TRACING_UNITS};
use crate::{NUM_TRACINGS, TRACING_NAMES};

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
];

/// Fig. 3: one panel per tracing, the target (black, dashed where it is not observed) and
/// the fit (colour); observed tracings framed in red.
pub fn fit_svg(
    title: &str,
    target: &[Option<Vec<f64>>],
    fitted: &[Vec<f64>],
    observed: &[usize],
    dt: f64,
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (2000, 2000)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, ("sans-serif", 28)).map_err(err)?;
        let cells = root.split_evenly((8, 8));
        for (i, area) in cells.iter().enumerate().take(NUM_TRACINGS) {
            let obs = observed.contains(&i);
            panel(area, i, target[i].as_deref(), &fitted[i], obs, dt)?;
        }
        // Legend in the last cell.
        let legend = &cells[63];
        let style = ("sans-serif", 18).into_font();
        legend
            .draw(&Text::new("black: target", (10, 20), style.clone()))
            .map_err(err)?;
        legend
            .draw(&Text::new(
                "blue: fitted",
                (10, 50),
                style.clone().color(&PALETTE[0]),
            ))
            .map_err(err)?;
        legend
            .draw(&Text::new(
                "red frame: observed",
                (10, 80),
                style.color(&RED),
            ))
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

fn panel(
    area: &Area,
    i: usize,
    target: Option<&[f64]>,
    fitted: &[f64],
    observed: bool,
    dt: f64,
) -> Result<(), String> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for s in [Some(fitted), target].into_iter().flatten() {
        let st = SeriesStats::of(s);
        lo = lo.min(st.min);
        hi = hi.max(st.max);
    }
    let pad = ((hi - lo) * 0.08).max(1e-6);
    let t_end = fitted.len() as f64 * dt;
    if observed {
        let (w, h) = area.dim_in_pixel();
        area.draw(&Rectangle::new(
            [(1, 1), (w as i32 - 2, h as i32 - 2)],
            RED.stroke_width(4),
        ))
        .map_err(err)?;
    }
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!("{} ({})", TRACING_NAMES[i], TRACING_UNITS[i]),
            ("sans-serif", 16),
        )
        .margin(8)
        .x_label_area_size(18)
        .y_label_area_size(38)
        .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_labels(3)
        .y_labels(4)
        .light_line_style(WHITE.mix(0.0))
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(err)?;
    let xs = |s: &[f64]| -> Vec<(f64, f64)> {
        s.iter()
            .enumerate()
            .map(|(k, &v)| (k as f64 * dt, v))
            .collect()
    };
    if let Some(t) = target {
        let style = BLACK.stroke_width(if observed { 3 } else { 2 });
        if observed {
            chart
                .draw_series(LineSeries::new(xs(t), style))
                .map_err(err)?;
        } else {
            chart
                .draw_series(DashedLineSeries::new(xs(t), 6, 4, style))
                .map_err(err)?;
        }
    }
    chart
        .draw_series(LineSeries::new(xs(fitted), PALETTE[0].stroke_width(2)))
        .map_err(err)?;
    Ok(())
}

/// Fig. 4: σ against |x̄| for every parameter, one colour per method, log–log.
pub fn spread_svg(title: &str, methods: &[(String, Vec<(f64, f64)>)]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let floor = 1e-3;
        let mut top: f64 = 1.0;
        for (_, pts) in methods {
            for &(x, y) in pts {
                top = top.max(x.abs()).max(y.abs());
            }
        }
        let top = top * 2.0;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d((floor..top).log_scale(), (floor..top).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("|x̄|: |mean % difference from the truth|")
            .y_desc("σ: 100·sd/mean over the guesses")
            .draw()
            .map_err(err)?;
        for (k, (label, pts)) in methods.iter().enumerate() {
            let c = PALETTE[k % PALETTE.len()];
            chart
                .draw_series(pts.iter().map(|&(x, y)| {
                    Circle::new((x.abs().max(floor), y.abs().max(floor)), 4, c.filled())
                }))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Figs. 5–6: grouped bars of x̄ for each parameter (rows of `names`), one bar per series.
pub fn bars_svg(
    title: &str,
    names: &[&str],
    series: &[(String, Vec<f64>)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1200, 650)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut m: f64 = 1.0;
        for (_, v) in series {
            for x in v {
                if x.is_finite() {
                    m = m.max(x.abs());
                }
            }
        }
        let m = m * 1.15;
        let n = names.len() as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n, -m..m)
            .map_err(err)?;
        let names_owned: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        chart
            .configure_mesh()
            .x_labels(names.len() * 2 + 1)
            .x_label_formatter(&|x| {
                let k = x.floor() as usize;
                if (x - x.floor() - 0.5).abs() < 1e-6 && k < names_owned.len() {
                    names_owned[k].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("x̄ (% difference from the truth)")
            .disable_x_mesh()
            .draw()
            .map_err(err)?;
        let s = series.len() as f64;
        let w = 0.8 / s;
        for (j, (label, vals)) in series.iter().enumerate() {
            let c = PALETTE[j % PALETTE.len()];
            chart
                .draw_series(vals.iter().enumerate().filter(|(_, v)| v.is_finite()).map(
                    |(k, &v)| {
                        let x0 = k as f64 + 0.1 + j as f64 * w;
                        Rectangle::new([(x0, 0.0), (x0 + w * 0.9, v)], c.filled())
                    },
                ))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
        }
        chart
            .draw_series(LineSeries::new(
                [(0.0, 0.0), (n, 0.0)],
                BLACK.stroke_width(1),
            ))
            .map_err(err)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Fig. 7: `values[r][c]` (% change of the PI of site c for +1% of parameter r) as a
/// heatmap, blue for decreases, red for increases, saturating at ±`cap`%.
pub fn heatmap_svg(
    title: &str,
    rows: &[&str],
    cols: &[&str],
    values: &[Vec<f64>],
) -> Result<String, String> {
    let cell_w = 60;
    let cell_h = 16;
    let left = 90;
    let topm = 110;
    let width = left + cell_w * cols.len() as u32 + 140;
    let height = topm + cell_h * rows.len() as u32 + 30;
    let cap = values
        .iter()
        .flatten()
        .filter(|v| v.is_finite())
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-9);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        root.draw(&Text::new(title, (10, 10), ("sans-serif", 20)))
            .map_err(err)?;
        let font = ("sans-serif", 12).into_font();
        for (c, name) in cols.iter().enumerate() {
            let x = left as i32 + c as i32 * cell_w as i32 + 4;
            root.draw(&Text::new(
                name.to_string(),
                (x, topm as i32 - 8),
                font.clone().transform(FontTransform::Rotate270),
            ))
            .map_err(err)?;
        }
        for (r, name) in rows.iter().enumerate() {
            let y = topm as i32 + r as i32 * cell_h as i32;
            root.draw(&Text::new(name.to_string(), (8, y + 2), font.clone()))
                .map_err(err)?;
            for (c, &v) in values[r].iter().enumerate() {
                let x = left as i32 + c as i32 * cell_w as i32;
                let t = (v / cap).clamp(-1.0, 1.0);
                let color = if t >= 0.0 {
                    RGBColor(255, (255.0 * (1.0 - t)) as u8, (255.0 * (1.0 - t)) as u8)
                } else {
                    RGBColor((255.0 * (1.0 + t)) as u8, (255.0 * (1.0 + t)) as u8, 255)
                };
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell_w as i32 - 1, y + cell_h as i32 - 1)],
                    color.filled(),
                ))
                .map_err(err)?;
            }
        }
        let lx = left as i32 + cell_w as i32 * cols.len() as i32 + 20;
        root.draw(&Text::new(
            format!("red: +{cap:.2}%"),
            (lx, topm as i32),
            font.clone().color(&RED),
        ))
        .map_err(err)?;
        root.draw(&Text::new(
            format!("blue: −{cap:.2}%"),
            (lx, topm as i32 + 20),
            font.color(&BLUE),
        ))
        .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The EnKF's convergence: for each series (a parameter), the % difference of the ensemble
/// mean from the truth (top) and the ensemble sd of log θ in % (bottom), over the
/// assimilation steps.
pub fn convergence_svg(
    title: &str,
    steps: &[f64],
    mean_err: &[(String, Vec<f64>)],
    sd: &[(String, Vec<f64>)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1100, 900)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
        let (top, bottom) = root.split_vertically(430);
        let x_end = steps.last().copied().unwrap_or(1.0).max(1.0);
        let colors: Vec<RGBColor> = (0..12)
            .map(|k| {
                let base = PALETTE[k % PALETTE.len()];
                if k < PALETTE.len() {
                    base
                } else {
                    RGBColor(base.0 / 2, base.1 / 2, base.2 / 2)
                }
            })
            .collect();
        for (area, data, desc) in [
            (&top, mean_err, "ensemble mean − truth (%)"),
            (&bottom, sd, "ensemble sd of log θ (%)"),
        ] {
            let mut lo: f64 = 0.0;
            let mut hi: f64 = 0.0;
            for (_, v) in data {
                for x in v.iter().filter(|x| x.is_finite()) {
                    lo = lo.min(*x);
                    hi = hi.max(*x);
                }
            }
            let pad = ((hi - lo) * 0.05).max(1e-3);
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(35)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..x_end, (lo - pad)..(hi + pad))
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("assimilation step")
                .y_desc(desc)
                .draw()
                .map_err(err)?;
            for (k, (label, v)) in data.iter().enumerate() {
                let c = colors[k % colors.len()];
                chart
                    .draw_series(LineSeries::new(
                        steps
                            .iter()
                            .copied()
                            .zip(v.iter().copied())
                            .filter(|(_, y)| y.is_finite()),
                        c.stroke_width(2),
                    ))
                    .map_err(err)?
                    .label(label.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK.mix(0.3))
                .draw()
                .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Estimates ± 95% intervals against the truth: per parameter (x), the estimate divided by
/// the truth (dot) and its interval (bar), log scale, the truth the line at 1; intervals
/// that miss the truth in red.
pub fn intervals_svg(
    title: &str,
    names: &[String],
    ratio: &[(f64, f64, f64)],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let width = (300 + 22 * names.len()).clamp(700, 1800) as u32;
        let root = SVGBackend::with_string(&mut svg, (width, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (mut lo, mut hi) = (0.5f64, 2.0f64);
        for &(e, a, b) in ratio {
            for v in [e, a, b] {
                if v.is_finite() && v > 0.0 {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
        }
        let (lo, hi) = ((lo / 1.2).max(1e-3), (hi * 1.2).min(1e3));
        let n = names.len() as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(80)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n, (lo..hi).log_scale())
            .map_err(err)?;
        let owned: Vec<String> = names.to_vec();
        chart
            .configure_mesh()
            .x_labels(names.len() * 2 + 1)
            .x_label_formatter(&|x| {
                let k = x.floor() as usize;
                if (x - x.floor() - 0.5).abs() < 1e-6 && k < owned.len() {
                    owned[k].clone()
                } else {
                    String::new()
                }
            })
            .x_label_style(
                ("sans-serif", 11)
                    .into_font()
                    .transform(FontTransform::Rotate90),
            )
            .y_desc("estimate / truth, with the 95% interval")
            .disable_x_mesh()
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                [(0.0, 1.0), (n, 1.0)],
                BLACK.stroke_width(1),
            ))
            .map_err(err)?;
        for (k, &(e, a, b)) in ratio.iter().enumerate() {
            let x = k as f64 + 0.5;
            let c = if a <= 1.0 && 1.0 <= b {
                PALETTE[0]
            } else {
                PALETTE[1]
            };
            let (a, b) = (a.clamp(lo, hi), b.clamp(lo, hi));
            chart
                .draw_series(LineSeries::new([(x, a), (x, b)], c.stroke_width(2)))
                .map_err(err)?;
            if e.is_finite() && e > 0.0 {
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (x, e.clamp(lo, hi)),
                        3,
                        c.filled(),
                    )))
                    .map_err(err)?;
            }
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}
