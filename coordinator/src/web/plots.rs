//! Small SVG plots for the page: one observed tracing, the target against the current fit.

use plotters::prelude::*;

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("plot: {e:?}")
}

/// The target (black) and fitted (red) cycle of one tracing, `dt` apart.
pub fn tracing_svg(name: &str, target: &[f64], fitted: &[f64], dt: f64) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (360, 220)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let finite = target
            .iter()
            .chain(fitted)
            .copied()
            .filter(|v| v.is_finite());
        let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let (lo, hi) = if lo.is_finite() && hi > lo {
            let pad = 0.05 * (hi - lo);
            (lo - pad, hi + pad)
        } else if lo.is_finite() {
            (lo - 1.0, lo + 1.0)
        } else {
            (0.0, 1.0)
        };
        let n = target.len().max(fitted.len()).max(2);
        let t_end = (n - 1) as f64 * dt;
        let mut chart = ChartBuilder::on(&root)
            .caption(name, ("sans-serif", 16))
            .margin(6)
            .x_label_area_size(26)
            .y_label_area_size(44)
            .build_cartesian_2d(0.0..t_end, lo..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_labels(4)
            .y_labels(4)
            .x_desc("t (s)")
            .label_style(("sans-serif", 11))
            .light_line_style(WHITE)
            .draw()
            .map_err(err)?;
        let pts = |v: &[f64]| -> Vec<(f64, f64)> {
            v.iter()
                .enumerate()
                .filter(|(_, y)| y.is_finite())
                .map(|(k, &y)| (k as f64 * dt, y))
                .collect()
        };
        chart
            .draw_series(LineSeries::new(pts(target), BLACK.stroke_width(2)))
            .map_err(err)?
            .label("target")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], BLACK.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(pts(fitted), RED.stroke_width(1)))
            .map_err(err)?
            .label("fit")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 14, y)], RED));
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 11))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tracing_plot_is_an_svg_with_both_lines() {
        let t: Vec<f64> = (0..100).map(|k| (k as f64 * 0.1).sin()).collect();
        let f: Vec<f64> = t.iter().map(|v| v * 0.9).collect();
        let s = tracing_svg("Q_UA", &t, &f, 0.004).unwrap();
        assert!(s.starts_with("<svg"));
        assert!(s.contains("Q_UA"));
        // Two data lines and two legend strokes.
        assert!(s.matches("<polyline").count() >= 2, "{s}");
    }
}
