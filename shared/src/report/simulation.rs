//! Files a forward run is written to: the tracings as CSV, their summary as JSON and a
//! multi-panel SVG plot in the spirit of the paper's Fig. 3.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use plotters::prelude::*;

use crate::model::tracings::{SeriesStats, TRACING_UNITS};
use crate::{NUM_TRACINGS, TRACING_NAMES, Tracings, pulsatility_index};

/// Summary of one tracing over the recorded samples.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TracingSummary {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
    /// Pulsatility index (max − min)/mean.
    pub pi: f64,
}

/// Per-tracing summary, keyed by tracing name (MODEL.md §3 order is kept by the CSV; JSON
/// objects are keyed, so order does not matter there).
pub fn summary(t: &Tracings) -> BTreeMap<&'static str, TracingSummary> {
    (0..NUM_TRACINGS)
        .map(|i| {
            let s = t.series(i);
            let st = SeriesStats::of(s);
            let sum = TracingSummary {
                mean: st.mean,
                min: st.min,
                max: st.max,
                pi: pulsatility_index(s),
            };
            (TRACING_NAMES[i], sum)
        })
        .collect()
}

/// The tracings as CSV: header `t` and the 59 names, one row per sample, `t` in seconds
/// since the start of the simulation. Numbers are written in the shortest form that
/// reads back to the same `f64`.
pub fn tracings_csv(t: &Tracings) -> String {
    let mut out = String::with_capacity(t.samples * NUM_TRACINGS * 20);
    out.push('t');
    for name in TRACING_NAMES {
        out.push(',');
        out.push_str(name);
    }
    out.push('\n');
    for k in 0..t.samples {
        write!(out, "{}", t.time(k)).unwrap();
        for i in 0..NUM_TRACINGS {
            write!(out, ",{}", t.series(i)[k]).unwrap();
        }
        out.push('\n');
    }
    out
}

/// Writes `contents` to `path` atomically (a temporary file renamed into place), so a
/// crash never leaves a half-written result.
pub fn write_atomic(path: &Path, contents: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(contents)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// The panels of the plot: a title and the tracings drawn in it.
const PANELS: [(&str, &[&str]); 12] = [
    ("Left heart pressures", &["p_LV", "p_LA", "p_AA"]),
    ("Right heart pressures", &["p_RV", "p_RA", "p_PA1"]),
    ("Ventricular volumes", &["V_LV", "V_RV", "V_LA", "V_RA"]),
    ("Ventricular outflow", &["Q_LV", "Q_RV"]),
    ("Atrioventricular valves", &["Q_MITR", "Q_TRIC"]),
    (
        "Aortic arch and duct",
        &["Q_AA", "Q_ADUC", "Q_ARCO", "Q_AODT"],
    ),
    ("Pulmonary circulation", &["Q_APOL", "Q_LUNG", "p_LUNG"]),
    ("Brain and upper body", &["Q_MCA", "Q_BR", "Q_SVC", "Q_UB"]),
    (
        "Umbilical circulation",
        &["Q_AOM", "Q_PLAC", "p_UV", "p_PLAC"],
    ),
    (
        "Liver and ductus venosus",
        &["Q_VDUC", "Q_HE", "Q_UV1", "Q_FO"],
    ),
    (
        "Abdominal organs and legs",
        &["Q_KID", "Q_INTE", "Q_LEG", "Q_IVC"],
    ),
    (
        "Arterial pressures",
        &["p_AO1", "p_AO2", "p_AO3", "p_AO4", "p_CA"],
    ),
];

/// The tracings drawn in the plot, panel by panel.
pub fn plotted_names() -> Vec<&'static str> {
    PANELS.iter().flat_map(|(_, n)| n.iter().copied()).collect()
}

const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
];

/// A multi-panel SVG of the recorded cycle (time in s since the start of the recording).
pub fn tracings_svg(t: &Tracings, title: &str) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1500, 1400)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let root = root
            .titled(title, ("sans-serif", 26))
            .map_err(|e| e.to_string())?;
        let areas = root.split_evenly((4, 3));
        let t0 = t.time(0);
        let times: Vec<f64> = (0..t.samples).map(|k| t.time(k) - t0).collect();
        let t_end = times.last().copied().unwrap_or(1.0).max(1e-9);
        for (area, (panel, names)) in areas.iter().zip(PANELS) {
            let idx: Vec<usize> = names
                .iter()
                .map(|n| {
                    TRACING_NAMES
                        .iter()
                        .position(|m| m == n)
                        .expect("known name")
                })
                .collect();
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for &i in &idx {
                let s = SeriesStats::of(t.series(i));
                lo = lo.min(s.min);
                hi = hi.max(s.max);
            }
            let pad = ((hi - lo) * 0.05).max(1e-6);
            let units: Vec<&str> = idx.iter().map(|&i| TRACING_UNITS[i]).collect();
            let mut units_dedup = units.clone();
            units_dedup.dedup();
            let mut chart = ChartBuilder::on(area)
                .caption(panel, ("sans-serif", 18))
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(50)
                .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("time in the recorded cycle (s)")
                .y_desc(units_dedup.join(", "))
                .x_labels(5)
                .y_labels(6)
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(|e| e.to_string())?;
            for (c, &i) in idx.iter().enumerate() {
                let color = COLORS[c % COLORS.len()];
                chart
                    .draw_series(LineSeries::new(
                        times.iter().copied().zip(t.series(i).iter().copied()),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| e.to_string())?
                    .label(TRACING_NAMES[i])
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK.mix(0.3))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// Writes `tracings.csv`, `summary.json` and `tracings.svg` into `dir` (created if need be).
pub fn write_run(dir: &Path, t: &Tracings, title: &str) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let io = |p: &Path, e: std::io::Error| format!("cannot write {}: {e}", p.display());
    let csv = dir.join("tracings.csv");
    write_atomic(&csv, tracings_csv(t).as_bytes()).map_err(|e| io(&csv, e))?;
    let json = dir.join("summary.json");
    let body = serde_json::to_string_pretty(&summary(t)).expect("finite numbers serialise");
    write_atomic(&json, body.as_bytes()).map_err(|e| io(&json, e))?;
    let svg = dir.join("tracings.svg");
    write_atomic(&svg, tracings_svg(t, title)?.as_bytes()).map_err(|e| io(&svg, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_draw_known_tracings_once_each() {
        let names = plotted_names();
        for n in &names {
            assert!(TRACING_NAMES.contains(n), "{n}");
        }
        // 42 of the 59 are drawn, each once; all are in the CSV and the summary.
        let mut unique = names.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), names.len());
        assert_eq!(names.len(), 42);
    }
}
